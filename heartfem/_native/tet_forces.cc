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
// p2_forces: quadratic tets element by element (gather 10 nodes once, n points, 30 forces), see
// p2_block.
// A further entry point, group_forces, runs the same formula on a group with K slots per point
// (EFG points: MLS supports of any size) in a ragged layout, see ragged_pass.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <vector>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif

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

// F = sum_s x_s (x) g_s (and Fd from v) over the slots [s0, s1) of one point.  Scalar: 18 FMAs
// and 9 loads a slot; it is load-bound, so with AVX2 gather_rows keeps each row F_i. as one 4-lane
// vector (lane 3 unused): F_i. += x_si * g_s, 6 vector FMAs and 7 loads a slot (~1.4x the EFG
// group kernel's speed on the LV patch; the nodal scatter after the stress stays scalar, where
// store-to-load forwarding serves the repeated nodes of neighbouring points best).
template <typename T, bool DAMP>
__attribute__((always_inline)) inline void gather_gradients(int64_t s0, int64_t s1, const T* __restrict x,
                                                            const T* __restrict v, const int32_t* __restrict sup,
                                                            const T* __restrict g, T (&F)[3][3], T (&Fd)[3][3]) {
  for (int64_t s = s0; s < s1; ++s) {
    const int64_t a = 3 * int64_t(sup[s]);
    const T gk[3] = {g[3 * s], g[3 * s + 1], g[3 * s + 2]};
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        F[i][j] += x[a + i] * gk[j];
        if (DAMP) Fd[i][j] += v[a + i] * gk[j];
      }
  }
}

#if defined(__AVX2__) && defined(__FMA__)
// 4-lane vectors of each precision, lane 3 unused (g_s is 3 values: masked load, never read past
// the slot array).
template <typename T> struct Lanes;
template <> struct Lanes<double> {
  using V = __m256d;
  static V zero() { return _mm256_setzero_pd(); }
  static V load3(const double* p) { return _mm256_maskload_pd(p, _mm256_set_epi64x(0, -1, -1, -1)); }
  static V bcast(const double* p) { return _mm256_broadcast_sd(p); }
  static V fma(V a, V b, V c) { return _mm256_fmadd_pd(a, b, c); }
  static void store(double* p, V v) { _mm256_storeu_pd(p, v); }
};
template <> struct Lanes<float> {
  using V = __m128;
  static V zero() { return _mm_setzero_ps(); }
  static V load3(const float* p) { return _mm_maskload_ps(p, _mm_set_epi32(0, -1, -1, -1)); }
  static V bcast(const float* p) { return _mm_broadcast_ss(p); }
  static V fma(V a, V b, V c) { return _mm_fmadd_ps(a, b, c); }
  static void store(float* p, V v) { _mm_storeu_ps(p, v); }
};

template <typename T, bool DAMP>
__attribute__((always_inline)) inline void gather_rows(int64_t s0, int64_t s1, const T* __restrict x,
                                                       const T* __restrict v, const int32_t* __restrict sup,
                                                       const T* __restrict g, T (&F)[3][3], T (&Fd)[3][3]) {
  using L = Lanes<T>;
  typename L::V F0 = L::zero(), F1 = F0, F2 = F0, D0 = F0, D1 = F0, D2 = F0;
  for (int64_t s = s0; s < s1; ++s) {
    const int64_t a = 3 * int64_t(sup[s]);
    const typename L::V gk = L::load3(g + 3 * s);
    F0 = L::fma(L::bcast(x + a), gk, F0);
    F1 = L::fma(L::bcast(x + a + 1), gk, F1);
    F2 = L::fma(L::bcast(x + a + 2), gk, F2);
    if (DAMP) {
      D0 = L::fma(L::bcast(v + a), gk, D0);
      D1 = L::fma(L::bcast(v + a + 1), gk, D1);
      D2 = L::fma(L::bcast(v + a + 2), gk, D2);
    }
  }
  T r[6][4];
  L::store(r[0], F0), L::store(r[1], F1), L::store(r[2], F2);
  L::store(r[3], D0), L::store(r[4], D1), L::store(r[5], D2);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) F[i][j] = r[i][j], Fd[i][j] = DAMP ? r[3 + i][j] : T(0);
}
#endif

// K-slot groups (EFG points: FE slots + an MLS support of any size) in a ragged layout: point q's
// live slots are s in [off[q], off[q+1]) with node sup[s] and gradient g[3s + j] = dN_s/dX_j.
// Only live slots are stored contiguously, so the pass reads exactly the support in use (a
// padded (Q,K) layout streams its padding through the cache: 19 MB a step for a fine LV patch).
// One pass over a point's slots accumulates F and Fd together, then the slot forces
// f_s = P gradN_s are added straight into the nodal forces f (no slot buffer, no second pass).
template <typename T, bool DAMP>
void ragged_pass(int64_t q0, int64_t q1, const T* __restrict x, const T* __restrict v,
                 const int32_t* __restrict off, const int32_t* __restrict sup, const T* __restrict g,
                 const T* __restrict w, T lam, T mu, T phi, T psi, T* __restrict f) {
  for (int64_t q = q0; q < q1; ++q) {
    const int64_t s0 = off[q], s1 = off[q + 1];
    if (w[q] == T(0) || s1 == s0) continue;
    T F[3][3] = {}, Fd[3][3] = {};
#if defined(__AVX2__) && defined(__FMA__)
    gather_rows<T, DAMP>(s0, s1, x, v, sup, g, F, Fd);
#else
    gather_gradients<T, DAMP>(s0, s1, x, v, sup, g, F, Fd);
#endif
    T P[3][3];
    point_stress<T, DAMP>(F, Fd, lam, mu, phi, psi, w[q], P);
    for (int64_t s = s0; s < s1; ++s) {
      const int64_t a = 3 * int64_t(sup[s]);
      const T gk[3] = {g[3 * s], g[3 * s + 1], g[3 * s + 2]};
      for (int i = 0; i < 3; ++i) f[a + i] += P[i][0] * gk[0] + P[i][1] * gk[1] + P[i][2] * gk[2];
    }
  }
}


// Quadratic (10-node, tetra10 order) tets, one element at a time: gather the element's 10 nodes
// once, evaluate its n quadrature points, accumulate its 30 force components, assemble once.
// The rest gradients are not stored per (point, node) (30 values a point) but as J^-1 of the
// isoparametric map at each point (9 values): dN_k/dX = J^-T dN_k/dxi, and with barycentric
// coordinates lam (lam_0 = 1 - xi - eta - zeta)
//   G_a = dx/dlam_a = (4 lam_a - 1) x_a + sum_{b != a} 4 lam_b x_ab      (x_ab: mid node of ab)
//   F = Fxi J^-1,  Fxi[:, j] = G_j - G_0                                 (= sum_k x_k (x) dN_k/dX)
//   B = P J^-T,  b_j = B[:, j], b_0 = -(b_1 + b_2 + b_3)
//   f_a += (4 lam_a - 1) b_a,  f_ab += 4 lam_b b_a + 4 lam_a b_b          (= P dN_k/dX)
// which is exact for curved tets too (J^-1 is that of the curved map at the point), and reads a
// third of the data of the stored gradients.  Elements go in blocks of kBlock: a block's nodes are
// gathered into local structure-of-arrays buffers, then each point is one vectorised loop over
// the block's elements.
constexpr int kBlock = 32;
// mid-edge nodes 4..9 of tetra10 (meshio/VTK): edges 01, 12, 02, 03, 13, 23
constexpr int kEdge[6][2] = {{0, 1}, {1, 2}, {0, 2}, {0, 3}, {1, 3}, {2, 3}};

// F = (G_{1..3} - G_0) J^-1 of the nodal values u (30 rows of a block: node k, component i at
// row 3k + i) for element e of the block.
template <typename T>
__attribute__((always_inline)) inline void p2_deformation(const T (*__restrict u)[kBlock], int64_t e,
                                                          const T (&c)[4], const T (&d)[4], const T (&Ji)[3][3],
                                                          T (&Fo)[3][3]) {
  T G[4][3];
  for (int a = 0; a < 4; ++a)
    for (int i = 0; i < 3; ++i) G[a][i] = c[a] * u[3 * a + i][e];
  for (int m = 0; m < 6; ++m) {
    const int a = kEdge[m][0], b = kEdge[m][1];
    for (int i = 0; i < 3; ++i) {
      const T um = u[3 * (4 + m) + i][e];
      G[a][i] += d[b] * um;
      G[b][i] += d[a] * um;
    }
  }
  for (int i = 0; i < 3; ++i)
    for (int mm = 0; mm < 3; ++mm) {
      T s = 0;
      for (int j = 0; j < 3; ++j) s += (G[j + 1][i] - G[0][i]) * Ji[j][mm];
      Fo[i][mm] = s;
    }
}

// Element forces fl[3k + i][e] of the elements [e0, e0 + nb) (nb <= kBlock).
template <typename T, bool DAMP>
void p2_block(int64_t e0, int64_t nb, int64_t E, int64_t n, const T* __restrict x, const T* __restrict v,
              const int32_t* __restrict tets, const T* __restrict jinv, const T* __restrict wt,
              const T* __restrict bary, T lam, T mu, T phi, T psi, T (&fl)[30][kBlock]) {
  T xl[30][kBlock], vl[DAMP ? 30 : 1][kBlock];
  for (int k = 0; k < 10; ++k) {
    const int32_t* tk = tets + k * E + e0;
    for (int64_t e = 0; e < nb; ++e) {
      const int64_t a = 3 * int64_t(tk[e]);
      for (int i = 0; i < 3; ++i) {
        xl[3 * k + i][e] = x[a + i];
        if (DAMP) vl[3 * k + i][e] = v[a + i];
      }
    }
  }
  for (int r = 0; r < 30; ++r)
    for (int64_t e = 0; e < nb; ++e) fl[r][e] = T(0);
  for (int64_t q = 0; q < n; ++q) {
    T c[4], d[4];
    for (int a = 0; a < 4; ++a) d[a] = T(4) * bary[4 * q + a], c[a] = d[a] - T(1);
    const T* J = jinv + q * 9 * E + e0;
    const T* W = wt + q * E + e0;
#pragma GCC ivdep
    for (int64_t e = 0; e < nb; ++e) {
      T Ji[3][3];
      for (int j = 0; j < 3; ++j)
        for (int m = 0; m < 3; ++m) Ji[j][m] = J[(3 * j + m) * E + e];
      T F[3][3], Fd[3][3] = {};
      p2_deformation<T>(xl, e, c, d, Ji, F);
      if (DAMP) p2_deformation<T>(vl, e, c, d, Ji, Fd);
      T P[3][3];
      point_stress<T, DAMP>(F, Fd, lam, mu, phi, psi, W[e], P);
      T b[4][3];
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) b[j + 1][i] = P[i][0] * Ji[j][0] + P[i][1] * Ji[j][1] + P[i][2] * Ji[j][2];
        b[0][i] = -(b[1][i] + b[2][i] + b[3][i]);
      }
      for (int a = 0; a < 4; ++a)
        for (int i = 0; i < 3; ++i) fl[3 * a + i][e] += c[a] * b[a][i];
      for (int m = 0; m < 6; ++m) {
        const int a = kEdge[m][0], bb = kEdge[m][1];
        for (int i = 0; i < 3; ++i) fl[3 * (4 + m) + i][e] += d[bb] * b[a][i] + d[a] * b[bb][i];
      }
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
ffi::Error GroupForcesImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<ffi::S32> off,
                           ffi::Buffer<ffi::S32> sup, ffi::Buffer<DT> grad, ffi::Buffer<DT> weight,
                           ffi::Buffer<DT> params, ffi::ResultBuffer<DT> out, bool damping, int64_t min_parallel) {
  const int64_t N = x.dimensions()[0];
  const int64_t Q = weight.dimensions()[0];
  const int64_t S = sup.element_count();
  if (off.element_count() != Q + 1 || grad.element_count() != 3 * S)
    return ffi::Error::InvalidArgument("group_forces: offsets must be (Q+1,), grad (S, 3) for S slots");
  const int32_t* o = off.typed_data();
  if (o[0] < 0 || o[Q] > S)
    return ffi::Error::InvalidArgument("group_forces: offsets out of range");
  const T* p = params.typed_data();
  const T lam = p[0], mu = p[1], phi = p[2], psi = p[3];
  const int64_t live = o[Q] - o[0];
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t parts = (live >= 4 * min_parallel) ? std::min<int64_t>(threads, 8) : 1;
  const int64_t chunk = (Q + parts - 1) / parts;
  T* f = out->typed_data();
  std::fill(f, f + 3 * N, T(0));
  // threads add into private copies of f (nodes are shared between points), summed at the end
  thread_local std::vector<T> priv;
  if (parts > 1 && priv.size() < size_t(3 * N * (parts - 1))) priv.resize(3 * N * (parts - 1));
  T* const privp = priv.data();  // a lambda names the *running* thread's thread_local: pass the pointer
  auto body = [&](int64_t lo, int64_t hi) {
    if (lo >= hi) return;  // an empty chunk (Q < parts): its buffer is never summed
    const int64_t part = lo / chunk;  // parallel_for's chunk index of [lo, hi)
    T* dst = part == 0 ? f : privp + 3 * N * (part - 1);
    if (part > 0) std::fill(dst, dst + 3 * N, T(0));
    if (damping)
      ragged_pass<T, true>(lo, hi, x.typed_data(), v.typed_data(), o, sup.typed_data(), grad.typed_data(),
                           weight.typed_data(), lam, mu, phi, psi, dst);
    else
      ragged_pass<T, false>(lo, hi, x.typed_data(), v.typed_data(), o, sup.typed_data(), grad.typed_data(),
                            weight.typed_data(), lam, mu, phi, psi, dst);
  };
  parallel_for(pool, Q, parts, body);
  for (int64_t part = 1; part < parts && part * chunk < Q; ++part) {
    const T* src = privp + 3 * N * (part - 1);
    for (int64_t i = 0; i < 3 * N; ++i) f[i] += src[i];
  }
  return ffi::Error::Success();
}


// Quadratic tets (p2_block): x, v (N, 3); tets (10, E) slot-major; jinv (n, 9, E) with
// jinv[q][3j + m][e] = (J^-1)_jm at point q of element e; wt (n, E) the points' rest volumes;
// bary (n, 4) the rule's barycentric points; params; the slot-major CSR incidence of the
// element slots (inc_ptr (N+1,), inc_idx (10E,), entry k*E + e).  assembly 0: element forces
// into slot planes, then the conflict-free node gather (node ranges split across threads);
// assembly 1: element forces added straight into f (threads add into private copies).
template <typename T, ffi::DataType DT>
ffi::Error P2ForcesImpl(ffi::ThreadPool pool, ffi::Buffer<DT> x, ffi::Buffer<DT> v, ffi::Buffer<ffi::S32> tets,
                        ffi::Buffer<DT> jinv, ffi::Buffer<DT> wt, ffi::Buffer<DT> bary, ffi::Buffer<DT> params,
                        ffi::Buffer<ffi::S32> inc_ptr, ffi::Buffer<ffi::S32> inc_idx, ffi::ResultBuffer<DT> out,
                        bool damping, int64_t min_parallel, int64_t assembly) {
  const int64_t N = x.dimensions()[0];
  const int64_t E = tets.element_count() / 10;
  const int64_t n = bary.element_count() / 4;
  if (tets.element_count() != 10 * E || bary.element_count() != 4 * n || jinv.element_count() != 9 * n * E ||
      wt.element_count() != n * E || inc_ptr.element_count() != N + 1 || inc_idx.element_count() != 10 * E)
    return ffi::Error::InvalidArgument("p2_forces: inconsistent shapes");
  if (assembly != 0 && assembly != 1) return ffi::Error::InvalidArgument("p2_forces: assembly must be 0 or 1");
  const T* p = params.typed_data();
  const T lam = p[0], mu = p[1], phi = p[2], psi = p[3];
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  const int64_t parts = (n * E >= min_parallel) ? std::min<int64_t>(threads, 8) : 1;
  const int64_t chunk = (E + parts - 1) / parts;
  T* f = out->typed_data();
  const int64_t plane = 10 * E + 1;
  thread_local std::vector<T> buf;  // assembly 0: slot planes; 1: private nodal copies
  const size_t need = assembly == 0 ? size_t(3 * plane) : size_t(parts > 1 ? 3 * N * (parts - 1) : 0);
  if (buf.size() < need) buf.resize(need);
  T* const bufp = buf.data();  // a lambda names the *running* thread's thread_local: pass the pointer
  if (assembly == 1) std::fill(f, f + 3 * N, T(0));
  auto body = [&](int64_t lo, int64_t hi) {
    if (lo >= hi) return;
    const int64_t part = lo / chunk;
    T* dst = nullptr;
    if (assembly == 1) {
      dst = part == 0 ? f : bufp + 3 * N * (part - 1);
      if (part > 0) std::fill(dst, dst + 3 * N, T(0));
    }
    const int32_t* tt = tets.typed_data();
    T fl[30][kBlock];
    for (int64_t e0 = lo; e0 < hi; e0 += kBlock) {
      const int64_t nb = std::min<int64_t>(kBlock, hi - e0);
      if (damping)
        p2_block<T, true>(e0, nb, E, n, x.typed_data(), v.typed_data(), tt, jinv.typed_data(), wt.typed_data(),
                          bary.typed_data(), lam, mu, phi, psi, fl);
      else
        p2_block<T, false>(e0, nb, E, n, x.typed_data(), v.typed_data(), tt, jinv.typed_data(), wt.typed_data(),
                           bary.typed_data(), lam, mu, phi, psi, fl);
      if (assembly == 0) {
        for (int k = 0; k < 10; ++k)
          for (int i = 0; i < 3; ++i) {
            T* dstp = bufp + i * plane + k * E + e0;
            for (int64_t e = 0; e < nb; ++e) dstp[e] = fl[3 * k + i][e];
          }
      } else {
        for (int64_t e = 0; e < nb; ++e)
          for (int k = 0; k < 10; ++k) {
            const int64_t a = 3 * int64_t(tt[k * E + e0 + e]);
            for (int i = 0; i < 3; ++i) dst[a + i] += fl[3 * k + i][e];
          }
      }
    }
  };
  parallel_for(pool, E, parts, body);
  if (assembly == 0) {
    for (int c = 0; c < 3; ++c) bufp[c * plane + 10 * E] = T(0);
    auto npass = [&](int64_t lo, int64_t hi) { node_pass<T>(lo, hi, plane, inc_ptr.typed_data(), inc_idx.typed_data(), bufp, f); };
    parallel_for(pool, N, parts, npass);
  } else {
    for (int64_t part = 1; part < parts && part * chunk < E; ++part) {
      const T* src = bufp + 3 * N * (part - 1);
      for (int64_t i = 0; i < 3 * N; ++i) f[i] += src[i];
    }
  }
  return ffi::Error::Success();
}

// Sparse interpolation rows (contact points of an EFG patch): y_s = sum_k val[s,k] x[idx[s,k]]
// (S, Kc), row s's len[s] entries first (the rest is padding, never read), and its transpose
// f_a = sum_{(s,k): idx[s,k] = a} val[s,k] fs_s.
template <typename T, ffi::DataType DT>
ffi::Error InterpImpl(ffi::Buffer<DT> x, ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> val, ffi::Buffer<ffi::S32> len,
                      ffi::ResultBuffer<DT> y) {
  const int64_t N = x.dimensions()[0], S = idx.dimensions()[0], K = idx.element_count() / std::max<int64_t>(S, 1);
  if (val.element_count() != S * K || y->element_count() != 3 * S || len.element_count() != S)
    return ffi::Error::InvalidArgument("interpolate: idx, val must be (S, K), len (S,) and y (S, 3)");
  const int32_t* n = len.typed_data();
  const int32_t* id = idx.typed_data();
  const T* w = val.typed_data();
  const T* xp = x.typed_data();
  T* out = y->typed_data();
  for (int64_t s = 0; s < S; ++s) {
    T y0 = 0, y1 = 0, y2 = 0;
    for (int64_t k = 0; k < std::min<int64_t>(n[s], K); ++k) {  // a row's entries come first
      const T c = w[s * K + k];
      const int64_t a = id[s * K + k];
      if (a < 0 || a >= N) return ffi::Error::InvalidArgument("interpolate: node index out of range");
      y0 += c * xp[3 * a], y1 += c * xp[3 * a + 1], y2 += c * xp[3 * a + 2];
    }
    out[3 * s] = y0, out[3 * s + 1] = y1, out[3 * s + 2] = y2;
  }
  return ffi::Error::Success();
}

template <typename T, ffi::DataType DT>
ffi::Error SpreadImpl(ffi::Buffer<DT> fs, ffi::Buffer<ffi::S32> idx, ffi::Buffer<DT> val, ffi::Buffer<ffi::S32> len,
                      ffi::ResultBuffer<DT> f) {
  const int64_t N = f->dimensions()[0], S = idx.dimensions()[0], K = idx.element_count() / std::max<int64_t>(S, 1);
  if (val.element_count() != S * K || fs.element_count() != 3 * S || len.element_count() != S)
    return ffi::Error::InvalidArgument("spread: idx, val must be (S, K), len (S,) and fs (S, 3)");
  const int32_t* n = len.typed_data();
  const int32_t* id = idx.typed_data();
  const T* w = val.typed_data();
  const T* g = fs.typed_data();
  T* out = f->typed_data();
  std::fill(out, out + 3 * N, T(0));
  for (int64_t s = 0; s < S; ++s)
    for (int64_t k = 0; k < std::min<int64_t>(n[s], K); ++k) {
      const T c = w[s * K + k];
      const int64_t a = id[s * K + k];
      if (a < 0 || a >= N) return ffi::Error::InvalidArgument("spread: node index out of range");
      out[3 * a] += c * g[3 * s], out[3 * a + 1] += c * g[3 * s + 1], out[3 * a + 2] += c * g[3 * s + 2];
    }
  return ffi::Error::Success();
}

}  // namespace

#define HEARTFEM_BIND(DT)                      \
  ffi::Ffi::Bind()                             \
      .Ctx<ffi::ThreadPool>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Ret<ffi::Buffer<DT>>()                  \
      .Attr<bool>("damping")                   \
      .Attr<int64_t>("min_parallel")

// the group kernel: x, v, offsets, support, grad, weight, params (ragged layout)
#define HEARTFEM_BIND_GROUP(DT)                \
  ffi::Ffi::Bind()                             \
      .Ctx<ffi::ThreadPool>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Ret<ffi::Buffer<DT>>()                  \
      .Attr<bool>("damping")                   \
      .Attr<int64_t>("min_parallel")

XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_tet_forces_f32, (TetForcesImpl<float, ffi::F32>), HEARTFEM_BIND(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_tet_forces_f64, (TetForcesImpl<double, ffi::F64>), HEARTFEM_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_group_forces_f32, (GroupForcesImpl<float, ffi::F32>), HEARTFEM_BIND_GROUP(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_group_forces_f64, (GroupForcesImpl<double, ffi::F64>), HEARTFEM_BIND_GROUP(ffi::F64));

// the quadratic-tet kernel: x, v, tets, jinv, wt, bary, params, inc_ptr, inc_idx
#define HEARTFEM_BIND_P2(DT)                   \
  ffi::Ffi::Bind()                             \
      .Ctx<ffi::ThreadPool>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<DT>>()                  \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Arg<ffi::Buffer<ffi::S32>>()            \
      .Ret<ffi::Buffer<DT>>()                  \
      .Attr<bool>("damping")                   \
      .Attr<int64_t>("min_parallel")           \
      .Attr<int64_t>("assembly")

XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_p2_forces_f32, (P2ForcesImpl<float, ffi::F32>), HEARTFEM_BIND_P2(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_p2_forces_f64, (P2ForcesImpl<double, ffi::F64>), HEARTFEM_BIND_P2(ffi::F64));

#define HEARTFEM_BIND_ROWS(DT) \
  ffi::Ffi::Bind()                   \
      .Arg<ffi::Buffer<DT>>()        \
      .Arg<ffi::Buffer<ffi::S32>>()  \
      .Arg<ffi::Buffer<DT>>()        \
      .Arg<ffi::Buffer<ffi::S32>>()  \
      .Ret<ffi::Buffer<DT>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_interpolate_f32, (InterpImpl<float, ffi::F32>), HEARTFEM_BIND_ROWS(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_interpolate_f64, (InterpImpl<double, ffi::F64>), HEARTFEM_BIND_ROWS(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_spread_f32, (SpreadImpl<float, ffi::F32>), HEARTFEM_BIND_ROWS(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(heartfem_spread_f64, (SpreadImpl<double, ffi::F64>), HEARTFEM_BIND_ROWS(ffi::F64));
