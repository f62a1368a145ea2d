// CPU kernel of the field's neighbourhood attention mixing (ovaf_app/field/attention.py wraps it).
//
// Per point n and head h, over the tokens tok_0 = t0[n] and tok_j = x_j + pos[j-1] + he[n] (j = 1..K) with
// x_j = nb[n, j-1] (given tokens, (N, K, D)) or x_j = W nb[n, j-1] (raw neighbour encodings (N, K, E)
// projected in here by W, passed transposed as Wt (E, D); the projection's bias is folded into pos by the
// caller):
//   s_hj = tok_j . R[n, h]   (R folds the query and key projections and the 1/sqrt(dh) scale)
//   a_h  = softmax_j(s_hj),  U[n, h] = sum_j a_hj tok_j.
// The projections around it are dense matmuls done by torch; this fuses what is left (the neighbour
// projection, token assembly, scores, softmax, weighted sum) so no (N, K, D), (N, S, D) or (N, S, H)
// temporaries are made. The backward also sums the pos and W gradients over points (partials per fixed
// chunk of points merged in chunk order: the same sums whatever the thread count).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int64_t kChunk = 1024;  // points per partial sum of the backward's pos / W gradients

void check(const at::Tensor& t, int64_t dim, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == at::kFloat && t.dim() == dim && t.is_contiguous(),
              name, " must be a contiguous CPU float32 tensor of dim ", dim);
}

inline float dot(const float* __restrict__ a, const float* __restrict__ b, int64_t D) {
  float s = 0.0f;
#pragma omp simd reduction(+ : s)
  for (int64_t d = 0; d < D; ++d) s += a[d] * b[d];
  return s;
}

struct Shapes {
  int64_t N, D, K, H, S, E;  // E: raw neighbour width (0: nb holds tokens)
};

// Tokens of point n into buf (S x D).
inline void tokens(const Shapes& s, const float* t0, const float* nb, const float* Wt, const float* pos,
                   const float* he, float* buf) {
  const int64_t D = s.D, K = s.K, E = s.E;
  for (int64_t d = 0; d < D; ++d) buf[d] = t0[d];
  for (int64_t j = 0; j < K; ++j) {
    float* __restrict__ b = buf + (j + 1) * D;
    const float* __restrict__ p = pos + j * D;
    if (Wt != nullptr) {
      const float* __restrict__ x = nb + j * E;
      for (int64_t d = 0; d < D; ++d) b[d] = p[d];
      for (int64_t e = 0; e < E; ++e) {  // b += Wt[e, :] x_e
        const float xe = x[e];
        const float* __restrict__ w = Wt + e * D;
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) b[d] += w[d] * xe;
      }
    } else {
      const float* __restrict__ x = nb + j * D;
      for (int64_t d = 0; d < D; ++d) b[d] = x[d] + p[d];
    }
    if (he != nullptr)
      for (int64_t d = 0; d < D; ++d) b[d] += he[d];
  }
}

Shapes shapes(const at::Tensor& t0, const at::Tensor& nb, const at::Tensor& Wt, const at::Tensor& R) {
  Shapes s{t0.size(0), t0.size(1), nb.size(1), R.size(1), nb.size(1) + 1, Wt.numel() > 0 ? Wt.size(0) : 0};
  TORCH_CHECK(nb.size(0) == s.N && R.size(0) == s.N && R.size(2) == s.D, "attention: shape mismatch");
  TORCH_CHECK(s.E > 0 ? (Wt.size(1) == s.D && nb.size(2) == s.E) : nb.size(2) == s.D, "attention: bad projection");
  return s;
}

}  // namespace

// -> {U (N, H, D), att (N, H, S)}. he may be empty (no heat embedding); Wt empty: nb holds the tokens.
std::vector<at::Tensor> attention_forward(at::Tensor t0, at::Tensor nb, at::Tensor pos, at::Tensor he, at::Tensor R,
                                          at::Tensor Wt) {
  check(t0, 2, "t0");
  check(nb, 3, "nb");
  check(pos, 2, "pos");
  check(R, 3, "R");
  if (Wt.numel() > 0) check(Wt, 2, "Wt");
  const Shapes s = shapes(t0, nb, Wt, R);
  const int64_t N = s.N, D = s.D, K = s.K, H = s.H, S = s.S;
  const int64_t nbw = s.E > 0 ? s.E : D;
  const bool has_he = he.numel() > 0;
  if (has_he) check(he, 2, "he");
  auto U = at::empty({N, H, D}, t0.options());
  auto A = at::empty({N, H, S}, t0.options());
  const float *T0 = t0.data_ptr<float>(), *NB = nb.data_ptr<float>(), *P = pos.data_ptr<float>();
  const float *HE = has_he ? he.data_ptr<float>() : nullptr, *RR = R.data_ptr<float>();
  const float* WW = s.E > 0 ? Wt.data_ptr<float>() : nullptr;
  float *UU = U.data_ptr<float>(), *AA = A.data_ptr<float>();
  at::parallel_for(0, N, 256, [&](int64_t b, int64_t e) {
    std::vector<float> buf(S * D);
    for (int64_t n = b; n < e; ++n) {
      tokens(s, T0 + n * D, NB + n * K * nbw, WW, P, HE ? HE + n * D : nullptr, buf.data());
      for (int64_t h = 0; h < H; ++h) {
        const float* __restrict__ r = RR + (n * H + h) * D;
        float* __restrict__ a = AA + (n * H + h) * S;
        float mx = -INFINITY;
        for (int64_t j = 0; j < S; ++j) {
          a[j] = dot(buf.data() + j * D, r, D);
          mx = std::max(mx, a[j]);
        }
        float z = 0.0f;
        for (int64_t j = 0; j < S; ++j) z += (a[j] = std::exp(a[j] - mx));
        const float iz = 1.0f / z;
        float* __restrict__ u = UU + (n * H + h) * D;
        for (int64_t d = 0; d < D; ++d) u[d] = 0.0f;
        for (int64_t j = 0; j < S; ++j) {
          const float w = (a[j] *= iz);
          const float* __restrict__ t = buf.data() + j * D;
#pragma omp simd
          for (int64_t d = 0; d < D; ++d) u[d] += w * t[d];
        }
      }
    }
  });
  return {U, A};
}

// Gradients of attention_forward given dU: {dt0 (N, D), dnb (like nb; empty unless want_dnb), dhe (N, D) or
// empty, dR (N, H, D), dpos (K, D), dWt (E, D) or empty}.
std::vector<at::Tensor> attention_backward(at::Tensor gU, at::Tensor t0, at::Tensor nb, at::Tensor pos,
                                           at::Tensor he, at::Tensor R, at::Tensor A, at::Tensor Wt, bool want_dnb) {
  gU = gU.contiguous();
  check(gU, 3, "gU");
  check(A, 3, "att");
  if (Wt.numel() > 0) check(Wt, 2, "Wt");
  const Shapes s = shapes(t0, nb, Wt, R);
  const int64_t N = s.N, D = s.D, K = s.K, H = s.H, S = s.S, E = s.E;
  const int64_t nbw = E > 0 ? E : D;
  const bool has_he = he.numel() > 0;
  auto dt0 = at::empty_like(t0), dR = at::empty_like(R);
  auto dnb = want_dnb ? at::empty_like(nb) : at::empty({0}, t0.options());
  auto dhe = has_he ? at::empty_like(he) : at::empty({0}, t0.options());
  const float *T0 = t0.data_ptr<float>(), *NB = nb.data_ptr<float>(), *P = pos.data_ptr<float>();
  const float *HE = has_he ? he.data_ptr<float>() : nullptr, *RR = R.data_ptr<float>();
  const float *GU = gU.data_ptr<float>(), *AA = A.data_ptr<float>();
  const float* WW = E > 0 ? Wt.data_ptr<float>() : nullptr;
  float *DT0 = dt0.data_ptr<float>(), *DR = dR.data_ptr<float>();
  float* DNB = want_dnb ? dnb.data_ptr<float>() : nullptr;
  float* DHE = has_he ? dhe.data_ptr<float>() : nullptr;
  // Fixed chunks of kChunk points (not one per thread), so the pos / W sums are added in the same order
  // whatever the thread count.
  const int64_t chunk = kChunk;
  const int64_t T = std::max<int64_t>(1, (N + chunk - 1) / chunk);
  const int64_t wsize = D * E;
  std::vector<float> part_pos(T * K * D, 0.0f), part_w(T * wsize, 0.0f);
  at::parallel_for(0, T, 1, [&](int64_t tb, int64_t te) {
    std::vector<float> buf(S * D), dtok(S * D), ga(S);
    for (int64_t t = tb; t < te; ++t) {
      float* __restrict__ ppos = part_pos.data() + t * K * D;
      float* __restrict__ pw = part_w.data() + t * wsize;
      for (int64_t n = t * chunk; n < std::min(N, (t + 1) * chunk); ++n) {
        tokens(s, T0 + n * D, NB + n * K * nbw, WW, P, HE ? HE + n * D : nullptr, buf.data());
        std::fill(dtok.begin(), dtok.end(), 0.0f);
        for (int64_t h = 0; h < H; ++h) {
          const float* __restrict__ g = GU + (n * H + h) * D;
          const float* __restrict__ r = RR + (n * H + h) * D;
          const float* a = AA + (n * H + h) * S;
          float m = 0.0f;
          for (int64_t j = 0; j < S; ++j) {
            ga[j] = dot(g, buf.data() + j * D, D);
            m += a[j] * ga[j];
          }
          float* __restrict__ dr = DR + (n * H + h) * D;
          for (int64_t d = 0; d < D; ++d) dr[d] = 0.0f;
          for (int64_t j = 0; j < S; ++j) {
            const float gs = a[j] * (ga[j] - m), aj = a[j];
            const float* __restrict__ tk = buf.data() + j * D;
            float* __restrict__ dt = dtok.data() + j * D;
#pragma omp simd
            for (int64_t d = 0; d < D; ++d) {
              dt[d] += aj * g[d] + gs * r[d];
              dr[d] += gs * tk[d];
            }
          }
        }
        for (int64_t d = 0; d < D; ++d) DT0[n * D + d] = dtok[d];
        float* dh = DHE ? DHE + n * D : nullptr;
        if (dh != nullptr)
          for (int64_t d = 0; d < D; ++d) dh[d] = 0.0f;
        for (int64_t j = 0; j < K; ++j) {
          const float* __restrict__ src = dtok.data() + (j + 1) * D;
          float* __restrict__ pp = ppos + j * D;
          for (int64_t d = 0; d < D; ++d) pp[d] += src[d];
          if (dh != nullptr)
            for (int64_t d = 0; d < D; ++d) dh[d] += src[d];
          if (E > 0) {
            const float* __restrict__ x = NB + (n * K + j) * E;
            for (int64_t e = 0; e < E; ++e) {  // dWt[e, :] += x_e dtok_j
              const float xe = x[e];
              float* __restrict__ wr = pw + e * D;
#pragma omp simd
              for (int64_t d = 0; d < D; ++d) wr[d] += xe * src[d];
            }
            if (DNB != nullptr) {
              float* __restrict__ dx = DNB + (n * K + j) * E;
              for (int64_t e = 0; e < E; ++e) dx[e] = dot(WW + e * D, src, D);
            }
          } else if (DNB != nullptr) {
            float* __restrict__ dst = DNB + (n * K + j) * D;
            for (int64_t d = 0; d < D; ++d) dst[d] = src[d];
          }
        }
      }
    }
  });
  auto dpos = at::zeros({K, D}, t0.options());
  auto dW = E > 0 ? at::zeros({E, D}, t0.options()) : at::empty({0}, t0.options());
  float* DP = dpos.data_ptr<float>();
  for (int64_t t = 0; t < T; ++t)
    for (int64_t i = 0; i < K * D; ++i) DP[i] += part_pos[t * K * D + i];
  if (E > 0) {
    float* DW = dW.data_ptr<float>();
    for (int64_t t = 0; t < T; ++t)
      for (int64_t i = 0; i < wsize; ++i) DW[i] += part_w[t * wsize + i];
  }
  return {dt0, dnb, dhe, dR, dpos, dW};
}
