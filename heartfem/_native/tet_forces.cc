// Fused internal-force kernel for linear tets on XLA's CPU backend (heartfem, MODEL.md eq 8).
//
// Pass 1, one vectorisable loop over elements e (structure-of-arrays inputs, so every load but
// the position gather is contiguous):
//   F = sum_k x_k (x) gradN_k,  eps = F^T F - I,  sigma = lam tr(eps) I + 2 mu eps
//   [+ nu = F^T Fdot + Fdot^T F,  sigma += phi tr(nu) I + 2 psi nu]
//   f_k = -(w/2) F sigma gradN_k          -> slot forces fe[c][k*Q + e]
// Pass 2, per node a: f_a = sum over its incidence list (CSR: ptr, idx) of slot forces (a
// gather, no scatter conflicts, so node ranges split across threads).
// Both passes split over XLA's intra-op thread pool when the mesh is large enough.
//
// A second entry point, group_forces, runs the same formula on a group with K slots per point
// (EFG points: padded MLS supports, zero gradients in the padding), point-major, see point_pass.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// First Piola-type point stress P = -(w/2) F sigma (the paper's law; Fd used only with DAMP),
// shared by both kernels: f_k = P gradN_k.
template <typename T, bool DAMP>
__attribute__((always_inline)) inline void point_stress(const T (&F)[3][3], const T (&Fd)[3][3], T lam, T mu,
                                                        T phi, T psi, T wq, T (&P)[3][3]) {
  T S[3][3];
  {
    T C[3][3];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) C[i][j] = F[0][i] * F[0][j] + F[1][i] * F[1][j] + F[2][i] * F[2][j];
    const T tr = C[0][0] + C[1][1] + C[2][2] - T(3);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) S[i][j] = T(2) * mu * (C[i][j] - (i == j ? T(1) : T(0))) + (i == j ? lam * tr : T(0));
  }
  if (DAMP) {
    T A[3][3];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) A[i][j] = F[0][i] * Fd[0][j] + F[1][i] * Fd[1][j] + F[2][i] * Fd[2][j];
    const T trn = T(2) * (A[0][0] + A[1][1] + A[2][2]);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) S[i][j] += T(2) * psi * (A[i][j] + A[j][i]) + (i == j ? phi * trn : T(0));
  }
  const T h = T(-0.5) * wq;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) P[i][j] = h * (F[i][0] * S[0][j] + F[i][1] * S[1][j] + F[i][2] * S[2][j]);
}

template <typename T, bool DAMP>
void element_pass(int64_t e0, int64_t e1, int64_t Q, const T* __restrict x, const T* __restrict v,
                  const int32_t* __restrict tets, const T* __restrict g, const T* __restrict w,
                  T lam, T mu, T phi, T psi, T* __restrict fe) {
  const int32_t* t0 = tets;
  const int32_t* t1 = tets + Q;
  const int32_t* t2 = tets + 2 * Q;
  const int32_t* t3 = tets + 3 * Q;
#pragma GCC ivdep
  for (int64_t e = e0; e < e1; ++e) {
    const int64_t a0 = 3 * int64_t(t0[e]), a1 = 3 * int64_t(t1[e]), a2 = 3 * int64_t(t2[e]),
                  a3 = 3 * int64_t(t3[e]);
    T gk[4][3];
    for (int k = 0; k < 4; ++k)
      for (int j = 0; j < 3; ++j) gk[k][j] = g[(3 * k + j) * Q + e];
    const int64_t a[4] = {a0, a1, a2, a3};
    T F[3][3];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        T s = 0;
        for (int k = 0; k < 4; ++k) s += x[a[k] + i] * gk[k][j];
        F[i][j] = s;
      }
    T Fd[3][3];
    if (DAMP) {
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          T s = 0;
          for (int k = 0; k < 4; ++k) s += v[a[k] + i] * gk[k][j];
          Fd[i][j] = s;
        }
    }
    T P[3][3];
    point_stress<T, DAMP>(F, Fd, lam, mu, phi, psi, w[e], P);
    for (int k = 0; k < 4; ++k)
      for (int i = 0; i < 3; ++i)
        fe[i * (4 * Q + 1) + k * Q + e] = P[i][0] * gk[k][0] + P[i][1] * gk[k][1] + P[i][2] * gk[k][2];
  }
}

template <typename T>
void node_pass(int64_t n0, int64_t n1, int64_t plane, const int32_t* __restrict ptr, const int32_t* __restrict idx,
               const T* __restrict fe, T* __restrict f) {
  // plane: slot forces of one component (K*Q entries) plus a zero pad entry
  const T* f0 = fe;
  const T* f1 = fe + plane;
  const T* f2 = fe + 2 * plane;
  for (int64_t n = n0; n < n1; ++n) {
    T s0 = 0, s1 = 0, s2 = 0;
    for (int32_t s = ptr[n]; s < ptr[n + 1]; ++s) {
      const int32_t r = idx[s];
      s0 += f0[r];
      s1 += f1[r];
      s2 += f2[r];
    }
    f[3 * n] = s0;
    f[3 * n + 1] = s1;
    f[3 * n + 2] = s2;
  }
}

// K-slot groups (EFG points: FE slots + a padded MLS support), point-major layout:
//   sup (Q,K) node indices, g (Q,3,K) with g[(q*3 + j)*K + k] = dN_k/dX_j, w (Q,), cnt (Q,) the
//   number of live slots of each point, which come first in its row (see NativeGroup).
// One pass over the live slots accumulates F and Fd together (each gradient loaded once), so the
// cost follows the live support (~25 slots here), not the padded capacity K (~58): 2.5x less
// than separate per-row SIMD reductions over all K slots.  Points with w = 0 or cnt = 0
// (capacity padding) are skipped: the incidence never reads their slots.
// Slot forces go to fe[c*(K*Q+1) + q*K + k].
template <typename T, bool DAMP>
void point_pass(int64_t q0, int64_t q1, int64_t K, int64_t Q, const T* __restrict x, const T* __restrict v,
                const int32_t* __restrict sup, const int32_t* __restrict cnt, const T* __restrict g,
                const T* __restrict w, T lam, T mu, T phi, T psi, T* __restrict fe) {
  const int64_t plane = K * Q + 1;
  for (int64_t q = q0; q < q1; ++q) {
    const int64_t n = cnt[q];
    if (w[q] == T(0) || n == 0) continue;
    const int32_t* s = sup + q * K;
    const T* g0 = g + (3 * q) * K;
    const T* g1 = g0 + K;
    const T* g2 = g1 + K;
    T F[3][3] = {}, Fd[3][3] = {};
    for (int64_t k = 0; k < n; ++k) {
      const int64_t a = 3 * int64_t(s[k]);
      const T gk[3] = {g0[k], g1[k], g2[k]};
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          F[i][j] += x[a + i] * gk[j];
          if (DAMP) Fd[i][j] += v[a + i] * gk[j];
        }
    }
    T P[3][3];
    point_stress<T, DAMP>(F, Fd, lam, mu, phi, psi, w[q], P);
    for (int i = 0; i < 3; ++i) {
      T* out = fe + i * plane + q * K;
      const T p0 = P[i][0], p1 = P[i][1], p2 = P[i][2];
#pragma omp simd
      for (int64_t k = 0; k < n; ++k) out[k] = p0 * g0[k] + p1 * g1[k] + p2 * g2[k];
    }
  }
}

// Run body(lo, hi) over [0, n) split into `parts` chunks on the pool; the caller runs one chunk.
template <typename Body>
void parallel_for(ffi::ThreadPool& pool, int64_t n, int64_t parts, Body body) {
  if (parts <= 1) {
    body(0, n);
    return;
  }
  std::atomic<int64_t> pending(parts - 1);
  const int64_t chunk = (n + parts - 1) / parts;
  for (int64_t p = 1; p < parts; ++p) {
    const int64_t lo = std::min(n, p * chunk), hi = std::min(n, (p + 1) * chunk);
    pool.Schedule([&, lo, hi] {
      body(lo, hi);
      pending.fetch_sub(1, std::memory_order_release);
    });
  }
  body(0, std::min(n, chunk));
  while (pending.load(std::memory_order_acquire) > 0) {
  }
}

template <typename T, ffi::DataType DT>
ffi::Error TetForcesImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<ffi::S32> tets,
                         ffi::Buffer<DT> grad, ffi::Buffer<DT> weight, ffi::Buffer<DT> params,
                         ffi::Buffer<ffi::S32> inc_ptr, ffi::Buffer<ffi::S32> inc_idx, ffi::ResultBuffer<DT> out,
                         bool damping,
                         int64_t min_parallel) {
  const int64_t N = x.dimensions()[0];
  const int64_t Q = weight.dimensions()[0];
  if (tets.element_count() != 4 * Q || grad.element_count() != 12 * Q || inc_ptr.element_count() != N + 1 ||
      inc_idx.element_count() != 4 * Q)
    return ffi::Error::InvalidArgument("tet_forces: inconsistent shapes");
  const T* p = params.typed_data();
  const T lam = p[0], mu = p[1], phi = p[2], psi = p[3];
  // slot-force planes: component c at fe + c*(4Q+1), entry k*Q + e; the last entry stays 0
  thread_local std::vector<T> buf;
  if (buf.size() < size_t(3 * (4 * Q + 1))) buf.resize(3 * (4 * Q + 1));
  T* fe = buf.data();
  for (int c = 0; c < 3; ++c) fe[c * (4 * Q + 1) + 4 * Q] = T(0);
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t parts = (Q >= min_parallel) ? std::min<int64_t>(threads, 8) : 1;
  auto epass = [&](int64_t lo, int64_t hi) {
    if (damping)
      element_pass<T, true>(lo, hi, Q, x.typed_data(), v.typed_data(), tets.typed_data(), grad.typed_data(),
                            weight.typed_data(), lam, mu, phi, psi, fe);
    else
      element_pass<T, false>(lo, hi, Q, x.typed_data(), v.typed_data(), tets.typed_data(), grad.typed_data(),
                             weight.typed_data(), lam, mu, phi, psi, fe);
  };
  parallel_for(pool, Q, parts, epass);
  auto npass = [&](int64_t lo, int64_t hi) { node_pass<T>(lo, hi, 4 * Q + 1, inc_ptr.typed_data(), inc_idx.typed_data(), fe, out->typed_data()); };
  parallel_for(pool, N, parts, npass);
  return ffi::Error::Success();
}

template <typename T, ffi::DataType DT>
ffi::Error GroupForcesImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<ffi::S32> sup,
                           ffi::Buffer<DT> grad, ffi::Buffer<DT> weight, ffi::Buffer<DT> params,
                           ffi::Buffer<ffi::S32> inc_ptr, ffi::Buffer<ffi::S32> inc_idx, ffi::Buffer<ffi::S32> count,
                           ffi::ResultBuffer<DT> out,
                           bool damping, int64_t min_parallel) {
  const int64_t N = x.dimensions()[0];
  const int64_t Q = weight.dimensions()[0];
  if (sup.dimensions().size() != 2 || sup.dimensions()[0] != Q)
    return ffi::Error::InvalidArgument("group_forces: support must be (Q, K)");
  const int64_t K = sup.dimensions()[1];
  if (grad.element_count() != 3 * K * Q || inc_ptr.element_count() != N + 1 || inc_idx.element_count() != K * Q ||
      count.element_count() != Q)
    return ffi::Error::InvalidArgument("group_forces: inconsistent shapes");
  const T* p = params.typed_data();
  const T lam = p[0], mu = p[1], phi = p[2], psi = p[3];
  const int64_t plane = K * Q + 1;
  thread_local std::vector<T> buf;
  if (buf.size() < size_t(3 * plane)) buf.resize(3 * plane);
  T* fe = buf.data();
  for (int c = 0; c < 3; ++c) fe[c * plane + K * Q] = T(0);
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  int64_t live = 0;  // threads only pay for a large live support
  for (int64_t q = 0; q < Q; ++q) live += count.typed_data()[q];
  const int64_t parts = (live >= 4 * min_parallel) ? std::min<int64_t>(threads, 8) : 1;
  auto ppass = [&](int64_t lo, int64_t hi) {
    if (damping)
      point_pass<T, true>(lo, hi, K, Q, x.typed_data(), v.typed_data(), sup.typed_data(), count.typed_data(),
                          grad.typed_data(), weight.typed_data(), lam, mu, phi, psi, fe);
    else
      point_pass<T, false>(lo, hi, K, Q, x.typed_data(), v.typed_data(), sup.typed_data(), count.typed_data(),
                           grad.typed_data(), weight.typed_data(), lam, mu, phi, psi, fe);
  };
  parallel_for(pool, Q, parts, ppass);
  auto npass = [&](int64_t lo, int64_t hi) {
    node_pass<T>(lo, hi, plane, inc_ptr.typed_data(), inc_idx.typed_data(), fe, out->typed_data());
  };
  parallel_for(pool, N, parts, npass);
  return ffi::Error::Success();
}

}  // namespace

#define HEARTFEM_BIND_ARGS(DT)                 \
  ffi::Ffi::Bind()                             \
      .Ctx<ffi::ThreadPool>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Arg<ffi::Buffer<ffi::S32>>()

#define HEARTFEM_BIND(DT)                      \
  HEARTFEM_BIND_ARGS(DT)                       \
      .Ret<ffi::Buffer<DT>>()                  \
      .Attr<bool>("damping")                   \
      .Attr<int64_t>("min_parallel")

// the group kernel also takes each point's live-slot count
#define HEARTFEM_BIND_GROUP(DT)                \
  HEARTFEM_BIND_ARGS(DT)                       \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Ret<ffi::Buffer<DT>>()                  \
      .Attr<bool>("damping")                   \
      .Attr<int64_t>("min_parallel")

XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_tet_forces_f32, (TetForcesImpl<float, ffi::F32>), HEARTFEM_BIND(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_tet_forces_f64, (TetForcesImpl<double, ffi::F64>), HEARTFEM_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_group_forces_f32, (GroupForcesImpl<float, ffi::F32>), HEARTFEM_BIND_GROUP(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_group_forces_f64, (GroupForcesImpl<double, ffi::F64>), HEARTFEM_BIND_GROUP(ffi::F64));
