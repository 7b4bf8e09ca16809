// Weakly compressible SPH: the fused particle pass of one step (density, walls, forces), for particlejax.sph.
//
// The same maths as particlejax/sph/model.py `_fluid_pass_xla` (its XLA version), particle by particle,
// over the Dense neighbour table idx (N, K) (entry N = empty):
//   1. fluid rows: density by summation  rho_a = m_a W(0) + sum_b m_b W_ab  (+ dt * delta term)
//      or by continuity, integrated exactly over the drift: d rho_a / dt = sum_b m_b v_ab . grad_a W_ab is the
//      time derivative of the kernel sum S_a = m_a W(0) + sum_b m_b W_ab, so
//      rho_a = rho_a^old + S_a(x) - S_a^old + dt * delta term  (S_a^old: the last pass's, State.kernel_sum);
//      delta-SPH (Molteni & Colagrossi 2009, hydrostatic part removed as Fourtakas et al. 2019) on the old
//      densities, fluid pairs only; pressure from the Tait or linear EOS;
//   2. wall rows (Adami, Hu & Adams 2012): p_w = (sum_f p_f W + g . sum_f rho_f r_wf W) / sum_f W,
//      rho_w = EOS^-1(p_w), ghost velocity -sum_f v_f W / sum_f W (no-slip viscosity);
//   3. fluid rows: symmetric pressure gradient, Monaghan artificial viscosity, Morris laminar viscosity,
//      gravity, damping; the closest wall neighbour of each fluid particle.
// One OpenMP parallel region, three loops (implicit barriers between them); each row is written by one
// thread only, so the result does not depend on the thread count.
//
// XLA FFI handler (jax.ffi): arguments x (N, D), v (N, D), rho_old (N), kernel_sum_old (n_fluid with
// continuity density, else 0), mass (N), idx (N, K) int32,
// params [dt, c0, rho0, alpha, nu, delta, p_bg, damping, gamma, h, cutoff^2, eta^2, w_scale, dw_scale,
// g_0..g_{D-1}, box_0..box_{D-1}]; results rho (N), p (N), acc (n_fluid, D), closest (n_fluid), kernel_sum
// (S_a at x; the size of kernel_sum_old);
// attributes n_fluid, kernel (0 gaussian, 1 cubic spline, 2 Wendland C2), density (0 summation,
// 1 continuity), eos (0 Tait, 1 linear), flags (bits: 1 artificial viscosity, 2 laminar viscosity,
// 4 delta-SPH, 8 gravity, 16 no-slip, 32 damping, 64 wall pressure floor at p_bg), periodic (bit per axis).

#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include <omp.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

enum Flags : int64_t { AV = 1, LAMINAR = 2, DELTA = 4, GRAVITY = 8, NO_SLIP = 16, DAMPING = 32, WALL_FLOOR = 64 };

template <typename T>
struct P {
  T dt, c0, rho0, alpha, nu, delta, pbg, damping, gamma, h, cut2, eta2, ws, dws;
  T g[3], box[3];
  int kernel, dim;
};

template <typename T>
inline T kw(T r, const P<T>& p) {
  const T q = r / p.h;
  if (p.kernel == 0) return q < T(3) ? p.ws * (std::exp(-(q * q)) - T(std::exp(-9.0))) : T(0);
  if (p.kernel == 1) {
    if (q < T(1)) return p.ws * (T(1) - T(1.5) * (q * q) + T(0.75) * (q * q * q));
    const T t = std::max(T(2) - q, T(0));
    return p.ws * (T(0.25) * (t * t * t));
  }
  const T t = std::max(T(1) - T(0.5) * q, T(0));
  if (p.dim == 1) return p.ws * (t * t * t) * (T(1.5) * q + T(1));
  return p.ws * ((t * t) * (t * t)) * (T(2) * q + T(1));
}

template <typename T>
inline T kdw(T r, const P<T>& p) {
  const T q = r / p.h;
  if (p.kernel == 0) return q < T(3) ? p.dws * (T(-2) * q * std::exp(-(q * q))) : T(0);
  if (p.kernel == 1) {
    if (q < T(1)) return p.dws * (T(-3) * q + T(2.25) * (q * q));
    const T t = std::max(T(2) - q, T(0));
    return p.dws * (T(-0.75) * (t * t));
  }
  const T t = std::max(T(1) - T(0.5) * q, T(0));
  if (p.dim == 1) return p.dws * (T(-3) * q) * (t * t);
  return p.dws * (T(-5) * q) * (t * t * t);
}

template <typename T>
inline T eos_p(T rho, const P<T>& p, int eos) {
  if (eos == 0) {
    const T b = p.rho0 * (p.c0 * p.c0) / p.gamma;
    return b * (std::pow(rho / p.rho0, p.gamma) - T(1)) + p.pbg;
  }
  return (p.c0 * p.c0) * (rho - p.rho0) + p.pbg;
}

template <typename T>
inline T eos_rho(T pr, const P<T>& p, int eos) {
  if (eos == 0) {
    const T b = p.rho0 * (p.c0 * p.c0) / p.gamma;
    return p.rho0 * std::pow(std::max((pr - p.pbg) / b + T(1), T(1e-3)), T(1) / p.gamma);
  }
  return std::max(p.rho0 + (pr - p.pbg) / (p.c0 * p.c0), T(1e-3) * p.rho0);
}

// displacement x_a - x_b (minimum image on periodic axes), its square norm; false when not a valid pair
template <typename T, int D>
inline bool pair(const T* x, int64_t a, int64_t b, int64_t n, const P<T>& p, int64_t periodic, T* d, T& r) {
  if (b >= n || b < 0) return false;
  T r2 = T(0);
  for (int k = 0; k < D; ++k) {
    T dk = x[a * D + k] - x[b * D + k];
    if (periodic & (int64_t(1) << k)) dk = dk - p.box[k] * std::nearbyint(dk / p.box[k]);
    d[k] = dk;
    r2 += dk * dk;
  }
  if (!(r2 < p.cut2)) return false;
  r = std::sqrt(r2);
  return true;
}

template <typename T, int D>
void run(const T* x, const T* v, const T* rho_old, const T* sum_old, const T* mass, const int32_t* idx, int64_t n, int64_t nf,
         int64_t K, const P<T>& p, int dens, int eos, int64_t flags, int64_t periodic, T* rho, T* pr, T* acc, T* closest,
         T* sum_new) {
  const int64_t nw = n - nf;
  std::vector<T> ghost(size_t(nw) * D + 1);
  const bool gravity = flags & GRAVITY, delta = flags & DELTA;
  const T w0 = kw<T>(T(0), p);
  // below ~2000 particles a thread costs more (wake-up, barriers) than it brings
  const int nthreads = std::max(1, std::min(omp_get_max_threads(), int(n / 2000)));
#pragma omp parallel num_threads(nthreads)
  {
#pragma omp for schedule(static)
    for (int64_t a = 0; a < nf; ++a) {
      const int32_t* nb = idx + a * K;
      T sum = T(0), dsum = T(0);
      T d[D], r;
      for (int64_t j = 0; j < K; ++j) {
        const int64_t b = nb[j];
        if (!pair<T, D>(x, a, b, n, p, periodic, d, r)) continue;
        const T mb = mass[b];
        sum += mb * kw<T>(r, p);
        if (delta) {
          const T dwr = kdw<T>(r, p) / r;
          T grad[D];
          for (int k = 0; k < D; ++k) grad[k] = dwr * d[k];
          if (b < nf) {
            T drho = rho_old[a] - rho_old[b];
            if (gravity) {
              T gd = T(0);
              for (int k = 0; k < D; ++k) gd += p.g[k] * d[k];
              drho = drho - p.rho0 * gd / (p.c0 * p.c0);
            }
            T dg = T(0);
            for (int k = 0; k < D; ++k) dg += d[k] * grad[k];
            dsum += mb / rho_old[b] * T(2) * drho * dg / (r * r + p.eta2);
          }
        }
      }
      const T kernel_sum = mass[a] * w0 + sum;
      const T dterm = delta ? p.dt * (p.delta * p.h * p.c0 * dsum) : T(0);
      T ra;
      if (dens == 0) {
        ra = kernel_sum + dterm;
      } else {
        ra = rho_old[a] + (kernel_sum - sum_old[a]) + dterm;
        sum_new[a] = kernel_sum;
      }
      rho[a] = ra;
      pr[a] = eos_p<T>(ra, p, eos);
    }
#pragma omp for schedule(static)
    for (int64_t w = nf; w < n; ++w) {
      const int32_t* nb = idx + w * K;
      T wsum = T(0), num = T(0), gnum = T(0), vs[D];
      for (int k = 0; k < D; ++k) vs[k] = T(0);
      T d[D], r;
      for (int64_t j = 0; j < K; ++j) {
        const int64_t b = nb[j];
        if (b >= nf) continue;
        if (!pair<T, D>(x, w, b, n, p, periodic, d, r)) continue;
        const T wk = kw<T>(r, p);
        wsum += wk;
        num += pr[b] * wk;
        if (gravity) {
          T gd = T(0);
          for (int k = 0; k < D; ++k) gd += p.g[k] * d[k];
          gnum += gd * rho[b] * wk;
        }
        for (int k = 0; k < D; ++k) vs[k] += v[b * D + k] * wk;
      }
      const bool has = wsum > T(0);
      const T inv = has ? T(1) / wsum : T(0);
      T pw = has ? (num + gnum) * inv : p.pbg;
      if ((flags & WALL_FLOOR) && pw < p.pbg) pw = p.pbg;
      pr[w] = pw;
      rho[w] = eos_rho<T>(pw, p, eos);
      for (int k = 0; k < D; ++k) ghost[(w - nf) * D + k] = -vs[k] * inv;
    }
#pragma omp for schedule(static)
    for (int64_t a = 0; a < nf; ++a) {
      const int32_t* nb = idx + a * K;
      const T ra = rho[a], pa = pr[a];
      const T pa_r = pa / (ra * ra);
      T ac[D];
      for (int k = 0; k < D; ++k) ac[k] = T(0);
      T cl = std::numeric_limits<T>::infinity();
      T d[D], r;
      for (int64_t j = 0; j < K; ++j) {
        const int64_t b = nb[j];
        if (!pair<T, D>(x, a, b, n, p, periodic, d, r)) continue;
        const bool wall = b >= nf;
        if (wall) cl = std::min(cl, r);
        const T mb = mass[b];
        const T rb = rho[b];
        const T dwr = kdw<T>(r, p) / r;
        T grad[D];
        for (int k = 0; k < D; ++k) grad[k] = dwr * d[k];
        T coef = -mb * (pa_r + pr[b] / (rb * rb));
        if (flags & AV) {
          T vr = T(0);
          for (int k = 0; k < D; ++k) vr += (v[a * D + k] - v[b * D + k]) * d[k];
          if (vr < T(0)) {
            const T mu = p.h * vr / (r * r + p.eta2);
            const T pi = -p.alpha * (T(0.5) * (p.c0 + p.c0)) * mu / (T(0.5) * (ra + rb));
            coef = coef - mb * pi;
          }
        }
        for (int k = 0; k < D; ++k) ac[k] += coef * grad[k];
        if ((flags & LAMINAR) && (!wall || (flags & NO_SLIP))) {
          T dg = T(0);
          for (int k = 0; k < D; ++k) dg += d[k] * grad[k];
          const T visc = mb * p.nu * (ra + rb) / (ra * rb) * dg / (r * r + p.eta2);
          for (int k = 0; k < D; ++k) {
            const T vb = wall ? ghost[(b - nf) * D + k] : v[b * D + k];
            ac[k] += visc * (v[a * D + k] - vb);
          }
        }
      }
      for (int k = 0; k < D; ++k) {
        T o = ac[k];
        if (gravity) o = o + p.g[k];
        if (flags & DAMPING) o = o - p.damping * v[a * D + k];
        acc[a * D + k] = o;
      }
      closest[a] = cl;
    }
  }
}

template <ffi::DataType DT>
ffi::Error SphPassImpl(ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<DT> rho_old, ffi::Buffer<DT> kernel_sum_old,
                       ffi::Buffer<DT> mass,
                       ffi::Buffer<ffi::DataType::S32> idx, ffi::Buffer<DT> prm, ffi::ResultBuffer<DT> rho,
                       ffi::ResultBuffer<DT> pr, ffi::ResultBuffer<DT> acc, ffi::ResultBuffer<DT> closest,
                       ffi::ResultBuffer<DT> kernel_sum, int64_t n_fluid,
                       int64_t kernel, int64_t density, int64_t eos, int64_t flags, int64_t periodic) {
  using T = ffi::NativeType<DT>;
  auto xd = x.dimensions();
  if (xd.size() != 2) return ffi::Error::InvalidArgument("sph_pass: x must be (N, D)");
  const int64_t n = xd[0], dim = xd[1];
  auto id = idx.dimensions();
  if (id.size() != 2 || id[0] != n) return ffi::Error::InvalidArgument("sph_pass: idx must be (N, K)");
  const int64_t K = id[1];
  if (dim < 1 || dim > 3) return ffi::Error::InvalidArgument("sph_pass: dim must be 1, 2 or 3");
  if (prm.element_count() != size_t(14 + 2 * dim)) return ffi::Error::InvalidArgument("sph_pass: params size mismatch");
  if (n_fluid < 0 || n_fluid > n) return ffi::Error::InvalidArgument("sph_pass: bad n_fluid");
  const size_t sums = density == 1 ? size_t(n_fluid) : 0;
  if (kernel_sum_old.element_count() != sums || kernel_sum->element_count() != sums)
    return ffi::Error::InvalidArgument("sph_pass: kernel_sum must have n_fluid entries with continuity density, else 0");
  const T* q = prm.typed_data();
  P<T> p;
  p.dt = q[0]; p.c0 = q[1]; p.rho0 = q[2]; p.alpha = q[3]; p.nu = q[4]; p.delta = q[5]; p.pbg = q[6];
  p.damping = q[7]; p.gamma = q[8]; p.h = q[9]; p.cut2 = q[10]; p.eta2 = q[11]; p.ws = q[12]; p.dws = q[13];
  for (int k = 0; k < 3; ++k) {
    p.g[k] = k < dim ? q[14 + k] : T(0);
    p.box[k] = k < dim ? q[14 + dim + k] : T(1);
  }
  p.kernel = int(kernel);
  p.dim = int(dim);
  const T* xs = x.typed_data();
  const T* vs = v.typed_data();
  const T* ro = rho_old.typed_data();
  const T* so = kernel_sum_old.typed_data();
  T* s_out = kernel_sum->typed_data();
  const T* ms = mass.typed_data();
  const int32_t* ix = idx.typed_data();
  T* r_out = rho->typed_data();
  T* p_out = pr->typed_data();
  T* a_out = acc->typed_data();
  T* c_out = closest->typed_data();
  if (dim == 1)
    run<T, 1>(xs, vs, ro, so, ms, ix, n, n_fluid, K, p, int(density), int(eos), flags, periodic, r_out, p_out, a_out, c_out,
              s_out);
  else if (dim == 2)
    run<T, 2>(xs, vs, ro, so, ms, ix, n, n_fluid, K, p, int(density), int(eos), flags, periodic, r_out, p_out, a_out, c_out,
              s_out);
  else
    run<T, 3>(xs, vs, ro, so, ms, ix, n, n_fluid, K, p, int(density), int(eos), flags, periodic, r_out, p_out, a_out, c_out,
              s_out);
  return ffi::Error::Success();
}

#define PJX_SPH_BIND(DT)                                                                                              \
  ffi::Ffi::Bind()                                                                                                    \
      .Arg<ffi::Buffer<DT>>()                                                                                         \
      .Arg<ffi::Buffer<DT>>()                                                                                         \
      .Arg<ffi::Buffer<DT>>()                                                                                         \
      .Arg<ffi::Buffer<DT>>()                                                                                         \
      .Arg<ffi::Buffer<DT>>()                                                                                         \
      .Arg<ffi::Buffer<ffi::DataType::S32>>()                                                                         \
      .Arg<ffi::Buffer<DT>>()                                                                                         \
      .Ret<ffi::Buffer<DT>>()                                                                                         \
      .Ret<ffi::Buffer<DT>>()                                                                                         \
      .Ret<ffi::Buffer<DT>>()                                                                                         \
      .Ret<ffi::Buffer<DT>>()                                                                                         \
      .Ret<ffi::Buffer<DT>>()                                                                                         \
      .Attr<int64_t>("n_fluid")                                                                                       \
      .Attr<int64_t>("kernel")                                                                                        \
      .Attr<int64_t>("density")                                                                                       \
      .Attr<int64_t>("eos")                                                                                           \
      .Attr<int64_t>("flags")                                                                                         \
      .Attr<int64_t>("periodic")

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(PjxSphPassF32, SphPassImpl<ffi::DataType::F32>, PJX_SPH_BIND(ffi::DataType::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(PjxSphPassF64, SphPassImpl<ffi::DataType::F64>, PJX_SPH_BIND(ffi::DataType::F64));

extern "C" int pjx_sph_max_threads() { return omp_get_max_threads(); }
