// D2Q9 lattice Boltzmann: fused collide + stream in one pass over memory, for particlejax.lbm.
//
// The same maths as particlejax/lbm/model.py `step` (its XLA version), node by node:
//   moments of the stored deviations h_i = f_i - w_i:  drho = sum h_i, j = sum h_i e_i (eq. 46);
//   F = body_force + rho * gravity, u = (j + F/2) / rho (Guo, Zheng & Shi 2002);
//   BGK / TRT collision with Guo's forcing term, written on the (i, opposite) pairs;
//   periodic streaming f_i(x + e_i) = f*_i(x) ("push": read one node, write its nine neighbours);
//   halfway bounce-back where x + e_i is solid: f_opp(i)(x) = f*_i(x) + 6 w_opp rho (e_opp . u_wall)
//   (Ladd 1994; the wall term only where that solid node moves); solid nodes hold zeros.
//
// Storage: nine separate planes (structure of arrays), updated in place. One step reads nine
// planes and writes nine: 72 B per cell in float32 (the ideal). Each thread sweeps its block of
// rows in order and copies a row into a small buffer (in cache) just before the row above pushes
// into it, so the writes land on cache lines that were just read (no write-allocate traffic) and
// XLA can keep the state in the same buffers across a while loop (no copies: the results alias
// the arguments). The bounce-back needs no extra pass over the populations: a push towards a
// solid node lands in that node's own slot (which nothing else writes), and a sparse fix-up pass,
// which scans only the 1-byte solid mask, moves it back into the fluid node's opposite slot and
// then zeroes the solid slots.
//
// XLA FFI handler (jax.ffi): arguments h_0..h_8 (ny, nx), solid (ny, nx) pred, moving (ny, nx) pred,
// params [tau, magic, bfx, bfy, gx, gy, uwx, uwy, trt]; results h_0..h_8 (aliased to the
// arguments); attributes steps (int64, steps advanced in one call) and has_solid (int64).
// Threads: OpenMP over blocks of rows, as many threads as the process's CPU affinity allows.

#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include <omp.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int EX[9] = {0, 1, 0, -1, 0, 1, -1, -1, 1};
constexpr int EY[9] = {0, 0, 1, 0, -1, 1, 1, -1, -1};
constexpr int OPP[9] = {0, 3, 4, 1, 2, 7, 8, 5, 6};

template <typename T>
struct Coef {
  T omega_p, omega_m;  // relaxation rates of the symmetric / antisymmetric parts (BGK: equal)
  T cp, cm;            // 1 - omega/2, Guo's weights of the forcing term
  T bfx, bfy, gx, gy;  // body force density and gravity
};

template <typename T>
constexpr T w_of(int i) {
  return i == 0 ? T(4.0 / 9.0) : (i < 5 ? T(1.0 / 9.0) : T(1.0 / 36.0));
}

// One node: pre-collision deviations in, post-collision deviations out (model._collide).
template <typename T, bool FORCE>
__attribute__((always_inline)) inline void collide(T h0, T h1, T h2, T h3, T h4, T h5, T h6, T h7, T h8, T& o0, T& o1, T& o2,
                                                   T& o3, T& o4, T& o5, T& o6, T& o7, T& o8, const Coef<T>& c) {
  // scalars, not arrays: gcc vectorises the row loop only when nothing is addressed through memory
  const T drho = h0 + h1 + h2 + h3 + h4 + h5 + h6 + h7 + h8;
  const T jx = (h1 - h3) + (h5 - h6) + (h8 - h7);
  const T jy = (h2 - h4) + (h5 + h6) - (h7 + h8);
  const T rho = T(1) + drho;
  const T inv = T(1) / rho;
  T fx = T(0), fy = T(0);
  if (FORCE) {
    fx = c.bfx + rho * c.gx;
    fy = c.bfy + rho * c.gy;
  }
  const T ux = (jx + T(0.5) * fx) * inv;
  const T uy = (jy + T(0.5) * fy) * inv;
  const T usq = T(1.5) * (ux * ux + uy * uy);
  const T uf = ux * fx + uy * fy;
  // rest population (purely symmetric)
  {
    const T feq0 = w_of<T>(0) * (drho + rho * (-usq));
    T v = h0 - c.omega_p * (h0 - feq0);
    if (FORCE) v += c.cp * (T(-3) * w_of<T>(0) * uf);
    o0 = v;
  }
#define PJX_PAIR(I, J, EXI, EYI)                                                           \
  {                                                                                        \
    constexpr T w = w_of<T>(I);                                                            \
    const T eu = T(EXI) * ux + T(EYI) * uy;                                                \
    const T a = rho * (T(4.5) * eu * eu - usq);                                            \
    const T b = rho * (T(3) * eu);                                                         \
    /* f_eq deviations of i and opposite: w (drho + a +- b) */                             \
    const T ep = w * (drho + a);                                                           \
    const T em = w * b;                                                                    \
    const T fp = T(0.5) * (h##I + h##J);                                                   \
    const T fm = T(0.5) * (h##I - h##J);                                                   \
    T dp = c.omega_p * (fp - ep);                                                          \
    T dm = c.omega_m * (fm - em);                                                          \
    if (FORCE) {                                                                           \
      const T ef = T(EXI) * fx + T(EYI) * fy;                                              \
      dp -= c.cp * (w * (T(9) * eu * ef - T(3) * uf));                                     \
      dm -= c.cm * (w * T(3) * ef);                                                        \
    }                                                                                      \
    o##I = h##I - dp - dm;                                                                 \
    o##J = h##J - dp + dm;                                                                 \
  }
  PJX_PAIR(1, 3, 1, 0)
  PJX_PAIR(2, 4, 0, 1)
  PJX_PAIR(5, 7, 1, 1)
  PJX_PAIR(6, 8, -1, 1)
#undef PJX_PAIR
}

// Collide row y, whose pre-step values are in the nine row buffers `src`, and push it into the
// planes `dst` (rows y - 1, y, y + 1; periodic wrap in x and y).
template <typename T, bool FORCE>
void push_row(T* const* src, T* const* dst, int64_t nx, int64_t ny, int64_t y, const Coef<T>& c) {
  const int64_t yn = (y + 1 == ny) ? 0 : y + 1;
  const int64_t ys = (y == 0) ? ny - 1 : y - 1;
  const T* __restrict a0 = src[0];
  const T* __restrict a1 = src[1];
  const T* __restrict a2 = src[2];
  const T* __restrict a3 = src[3];
  const T* __restrict a4 = src[4];
  const T* __restrict a5 = src[5];
  const T* __restrict a6 = src[6];
  const T* __restrict a7 = src[7];
  const T* __restrict a8 = src[8];
  // destination rows: y + e_y of each direction
  T* __restrict b0 = dst[0] + y * nx;
  T* __restrict b1 = dst[1] + y * nx;
  T* __restrict b2 = dst[2] + yn * nx;
  T* __restrict b3 = dst[3] + y * nx;
  T* __restrict b4 = dst[4] + ys * nx;
  T* __restrict b5 = dst[5] + yn * nx;
  T* __restrict b6 = dst[6] + yn * nx;
  T* __restrict b7 = dst[7] + ys * nx;
  T* __restrict b8 = dst[8] + ys * nx;
  auto node = [&](int64_t x, int64_t xm, int64_t xp) {
    T o0, o1, o2, o3, o4, o5, o6, o7, o8;
    collide<T, FORCE>(a0[x], a1[x], a2[x], a3[x], a4[x], a5[x], a6[x], a7[x], a8[x], o0, o1, o2, o3, o4, o5, o6, o7, o8, c);
    b0[x] = o0;
    b1[xp] = o1;
    b2[x] = o2;
    b3[xm] = o3;
    b4[x] = o4;
    b5[xp] = o5;
    b6[xm] = o6;
    b7[xm] = o7;
    b8[xp] = o8;
  };
  if (nx == 1) {
    node(0, 0, 0);
    return;
  }
  node(0, nx - 1, 1);
#pragma omp simd
  for (int64_t x = 1; x < nx - 1; ++x) {
    T o0, o1, o2, o3, o4, o5, o6, o7, o8;
    collide<T, FORCE>(a0[x], a1[x], a2[x], a3[x], a4[x], a5[x], a6[x], a7[x], a8[x], o0, o1, o2, o3, o4, o5, o6, o7, o8, c);
    b0[x] = o0;
    b1[x + 1] = o1;
    b2[x] = o2;
    b3[x - 1] = o3;
    b4[x] = o4;
    b5[x + 1] = o5;
    b6[x - 1] = o6;
    b7[x - 1] = o7;
    b8[x + 1] = o8;
  }
  node(nx - 1, nx - 2, 0);
}

// Bounce-back fix-up of row y: for each fluid node x with a solid neighbour s = x + e_i, the push
// left f*_i(x) in dst_i(s); move it to dst_opp(i)(x) and add the moving-wall term.
template <typename T>
void bounce_row(T* const* dst, const uint8_t* solid, const uint8_t* moving, int64_t nx, int64_t ny,
                int64_t y, T uwx, T uwy, uint8_t* near) {
  const int64_t yn = (y + 1 == ny) ? 0 : y + 1;
  const int64_t ys = (y == 0) ? ny - 1 : y - 1;
  const uint8_t* ms = solid + ys * nx;
  const uint8_t* m0 = solid + y * nx;
  const uint8_t* mn = solid + yn * nx;
  // near[x] != 0: fluid node with at least one solid neighbour (vectorised byte ORs)
  if (nx >= 3) {
    for (int64_t x = 1; x < nx - 1; ++x)
      near[x] = (ms[x - 1] | ms[x] | ms[x + 1] | m0[x - 1] | m0[x + 1] | mn[x - 1] | mn[x] | mn[x + 1]) & (m0[x] ^ 1);
  }
  for (int64_t x : {int64_t(0), nx - 1}) {
    const int64_t xm = x == 0 ? nx - 1 : x - 1, xp = x + 1 == nx ? 0 : x + 1;
    near[x] = (ms[xm] | ms[x] | ms[xp] | m0[xm] | m0[xp] | mn[xm] | mn[x] | mn[xp]) & (m0[x] ^ 1);
  }
  int64_t x0 = 0;
  while (x0 < nx) {
    // skip 8 fluid-interior nodes at a time
    if (x0 + 8 <= nx) {
      uint64_t word;
      std::memcpy(&word, near + x0, 8);
      if (!word) {
        x0 += 8;
        continue;
      }
    }
    const int64_t xe = x0 + 8 < nx ? x0 + 8 : nx;
    for (int64_t x = x0; x < xe; ++x) {
      if (!near[x]) continue;
      // rho after collision (= before, mass is conserved) from the nine values x pushed: dst_i(x + e_i)
      T rho = T(1);
      for (int i = 0; i < 9; ++i) {
        int64_t sx = x + EX[i], sy = y + EY[i];
        sx = sx < 0 ? nx - 1 : (sx == nx ? 0 : sx);
        sy = sy < 0 ? ny - 1 : (sy == ny ? 0 : sy);
        rho += dst[i][sy * nx + sx];
      }
      for (int i = 1; i < 9; ++i) {
        int64_t sx = x + EX[i], sy = y + EY[i];
        sx = sx < 0 ? nx - 1 : (sx == nx ? 0 : sx);
        sy = sy < 0 ? ny - 1 : (sy == ny ? 0 : sy);
        const int64_t s = sy * nx + sx;
        if (!solid[s]) continue;
        const int j = OPP[i];
        T v = dst[i][s];
        if (moving[s]) v += (T(6) * w_of<T>(j)) * rho * (T(EX[j]) * uwx + T(EY[j]) * uwy);
        dst[j][y * nx + x] = v;
      }
    }
    x0 = xe;
  }
}

template <typename T>
void zero_solid_row(T* const* dst, const uint8_t* solid, int64_t nx, int64_t y) {
  const uint8_t* m0 = solid + y * nx;
  for (int64_t x = 0; x < nx; ++x) {
    if (x + 8 <= nx) {
      uint64_t word;
      std::memcpy(&word, m0 + x, 8);
      if (!word) {
        x += 7;
        continue;
      }
    }
    if (m0[x])
      for (int i = 0; i < 9; ++i) dst[i][y * nx + x] = T(0);
  }
}

template <typename T>
inline void copy_row(T* const* f, int64_t nx, int64_t y, T* buf) {
  for (int i = 0; i < 9; ++i) std::memcpy(buf + i * nx, f[i] + y * nx, sizeof(T) * nx);
}

// A step ends with a barrier; below ~128 K cells per thread (a 256^2 lattice is cache-resident
// and takes ~0.2 ms a step) the barrier costs more than the second thread brings whenever the
// machine is shared (a preempted thread holds up the step by a scheduler time slice).
inline int64_t lattice_threads(int64_t nx, int64_t ny) {
  constexpr int64_t kMinCellsPerThread = int64_t(1) << 17;
  int64_t threads = omp_get_max_threads();
  if (threads > nx * ny / kMinCellsPerThread) threads = nx * ny / kMinCellsPerThread;
  return threads < 1 ? 1 : threads;
}

// `steps` steps in place on the planes f. The rows are cut into blocks (several per thread,
// handed out dynamically, so a thread the OS preempts on a busy machine does not hold up the
// step by a whole static share). A block [y0, y1) is swept in order; before a row is pushed into,
// its pre-step values are copied into a row buffer (in cache), so memory sees one read and one
// write of the nine planes per step. The first and last row of every block, which the
// neighbouring blocks push into, are saved before a barrier.
template <typename T, bool FORCE>
void advance(T* const* f, const uint8_t* solid, const uint8_t* moving, bool has_solid, int64_t nx, int64_t ny,
             int64_t steps, const Coef<T>& c, T uwx, T uwy) {
  constexpr int64_t kMinRows = 8;   // rows per block at least (the two saved rows are overhead)
  constexpr int64_t kPerThread = 4;  // blocks per thread
  const int64_t threads = lattice_threads(nx, ny);
  int64_t nblocks = threads * kPerThread;
  if (nblocks > ny / kMinRows) nblocks = ny / kMinRows;
  if (nblocks < 1) nblocks = 1;
  const int nthreads = int(nblocks < threads ? nblocks : threads);
  // first and last row of each block (uninitialised: every element is written before it is read)
  std::unique_ptr<T[]> edges_mem(new T[size_t(nblocks) * 2 * 9 * nx]);
  T* const edges = edges_mem.get();
  auto y_begin = [&](int64_t b) { return ny * b / nblocks; };
#pragma omp parallel num_threads(nthreads)
  {
    std::unique_ptr<T[]> mem(new T[size_t(2) * 9 * nx]);
    T* ring[2] = {mem.get(), mem.get() + 9 * nx};
    std::vector<uint8_t> near(has_solid ? nx : 0);
    T* rows_cur[9];
    for (int64_t s = 0; s < steps; ++s) {
#pragma omp for schedule(static)
      for (int64_t b = 0; b < nblocks; ++b) {
        copy_row(f, nx, y_begin(b), edges + (2 * b) * 9 * nx);
        copy_row(f, nx, y_begin(b + 1) - 1, edges + (2 * b + 1) * 9 * nx);
      }
#pragma omp for schedule(dynamic, 1)
      for (int64_t b = 0; b < nblocks; ++b) {
        const int64_t y0 = y_begin(b), y1 = y_begin(b + 1);
        T* first = edges + (2 * b) * 9 * nx;
        T* last = first + 9 * nx;
        T* cur = first;
        for (int64_t y = y0; y < y1; ++y) {
          T* next = nullptr;
          if (y + 1 < y1 - 1) {
            next = ring[(y - y0) & 1];
            copy_row(f, nx, y + 1, next);  // before row y pushes into it
          } else if (y + 1 == y1 - 1) {
            next = last;
          }
          if (y == y1 - 1) cur = last;  // a one-row block: its only row is both first and last
          for (int i = 0; i < 9; ++i) rows_cur[i] = cur + i * nx;
          push_row<T, FORCE>(rows_cur, f, nx, ny, y, c);
          cur = next;
        }
      }
      if (has_solid) {
#pragma omp for schedule(dynamic, 16)
        for (int64_t y = 0; y < ny; ++y) bounce_row<T>(f, solid, moving, nx, ny, y, uwx, uwy, near.data());
#pragma omp for schedule(dynamic, 16)
        for (int64_t y = 0; y < ny; ++y) zero_solid_row<T>(f, solid, nx, y);
      }
    }
  }
}

template <ffi::DataType DT>
ffi::Error LbmD2q9Impl(ffi::RemainingArgs args, ffi::RemainingRets rets, int64_t steps, int64_t has_solid) {
  using T = ffi::NativeType<DT>;
  if (args.size() != 12 || rets.size() != 9) return ffi::Error::InvalidArgument("lbm_d2q9: expected 12 arguments and 9 results");
  if (steps < 1) return ffi::Error::InvalidArgument("lbm_d2q9: steps must be >= 1");
  T* in[9];
  T* out[9];
  int64_t ny = 0, nx = 0;
  for (int i = 0; i < 9; ++i) {
    auto a = args.get<ffi::AnyBuffer>(i);
    if (!a.has_value()) return a.error();
    if (a->element_type() != DT) return ffi::Error::InvalidArgument("lbm_d2q9: population dtype mismatch");
    auto d = a->dimensions();
    if (d.size() != 2) return ffi::Error::InvalidArgument("lbm_d2q9: populations must be 2-D");
    if (i == 0) {
      ny = d[0];
      nx = d[1];
    } else if (d[0] != ny || d[1] != nx) {
      return ffi::Error::InvalidArgument("lbm_d2q9: population planes differ in shape");
    }
    in[i] = a->template typed_data<T>();
    auto r = rets.get<ffi::AnyBuffer>(i);
    if (!r.has_value()) return r.error();
    out[i] = (*r)->template typed_data<T>();
  }
  auto solid = args.get<ffi::AnyBuffer>(9);
  auto moving = args.get<ffi::AnyBuffer>(10);
  auto prm = args.get<ffi::AnyBuffer>(11);
  if (!solid.has_value() || !moving.has_value() || !prm.has_value()) return ffi::Error::InvalidArgument("lbm_d2q9: bad mask/params");
  if (solid->element_count() != size_t(nx * ny) || moving->element_count() != size_t(nx * ny) || prm->element_count() != 9)
    return ffi::Error::InvalidArgument("lbm_d2q9: mask or params size mismatch");
  // the results alias the inputs (input_output_aliases); if XLA ever hands separate buffers, copy first
  for (int i = 0; i < 9; ++i)
    if (out[i] != in[i]) std::memcpy(out[i], in[i], sizeof(T) * nx * ny);

  const T* p = prm->template typed_data<T>();
  const T tau = p[0], magic = p[1];
  Coef<T> c;
  c.omega_p = T(1) / tau;
  c.omega_m = p[8] != T(0) ? T(1) / (T(0.5) + magic / (tau - T(0.5))) : c.omega_p;
  c.cp = T(1) - T(0.5) * c.omega_p;
  c.cm = T(1) - T(0.5) * c.omega_m;
  c.bfx = p[2];
  c.bfy = p[3];
  c.gx = p[4];
  c.gy = p[5];
  const bool force = c.bfx != T(0) || c.bfy != T(0) || c.gx != T(0) || c.gy != T(0);
  const uint8_t* sm = reinterpret_cast<const uint8_t*>(solid->untyped_data());
  const uint8_t* mm = reinterpret_cast<const uint8_t*>(moving->untyped_data());
  if (force)
    advance<T, true>(out, sm, mm, has_solid != 0, nx, ny, steps, c, p[6], p[7]);
  else
    advance<T, false>(out, sm, mm, has_solid != 0, nx, ny, steps, c, p[6], p[7]);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PjxLbmD2q9F32, LbmD2q9Impl<ffi::DataType::F32>,
                              ffi::Ffi::Bind().RemainingArgs().RemainingRets().Attr<int64_t>("steps").Attr<int64_t>("has_solid"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(PjxLbmD2q9F64, LbmD2q9Impl<ffi::DataType::F64>,
                              ffi::Ffi::Bind().RemainingArgs().RemainingRets().Attr<int64_t>("steps").Attr<int64_t>("has_solid"));

extern "C" int pjx_lbm_d2q9_max_threads() { return omp_get_max_threads(); }
extern "C" int pjx_lbm_d2q9_threads(int64_t nx, int64_t ny) { return int(lattice_threads(nx, ny)); }
