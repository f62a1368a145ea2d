// CPU kernel of the field's neighbourhood attention mixing (ovaf_app/field/attention.py wraps it).
//
// Per point n and head h, over the tokens tok_0 = t0[n] and tok_j = nb[n, j-1] + pos[j-1] + he[n]:
//   s_hj = tok_j . R[n, h]   (R folds the query and key projections and the 1/sqrt(dh) scale)
//   a_h  = softmax_j(s_hj),  U[n, h] = sum_j a_hj tok_j.
// The projections around it are dense matmuls done by torch; this fuses what is left (token assembly,
// scores, softmax, weighted sum) so no (N, S, D) or (N, S, H) temporaries are made.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace {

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

// Tokens of point n into buf (S x D).
inline void tokens(const float* t0, const float* nb, const float* pos, const float* he, int64_t K, int64_t D,
                   float* buf) {
  for (int64_t d = 0; d < D; ++d) buf[d] = t0[d];
  for (int64_t j = 0; j < K; ++j) {
    float* b = buf + (j + 1) * D;
    const float* x = nb + j * D;
    const float* p = pos + j * D;
    if (he != nullptr) {
      for (int64_t d = 0; d < D; ++d) b[d] = x[d] + p[d] + he[d];
    } else {
      for (int64_t d = 0; d < D; ++d) b[d] = x[d] + p[d];
    }
  }
}

}  // namespace

// -> {U (N, H, D), att (N, H, S)}. he may be empty (no heat embedding).
std::vector<at::Tensor> attention_forward(at::Tensor t0, at::Tensor nb, at::Tensor pos, at::Tensor he, at::Tensor R) {
  check(t0, 2, "t0");
  check(nb, 3, "nb");
  check(pos, 2, "pos");
  check(R, 3, "R");
  const int64_t N = t0.size(0), D = t0.size(1), K = nb.size(1), H = R.size(1), S = K + 1;
  const bool has_he = he.numel() > 0;
  if (has_he) check(he, 2, "he");
  auto U = at::empty({N, H, D}, t0.options());
  auto A = at::empty({N, H, S}, t0.options());
  const float *T0 = t0.data_ptr<float>(), *NB = nb.data_ptr<float>(), *P = pos.data_ptr<float>();
  const float *HE = has_he ? he.data_ptr<float>() : nullptr, *RR = R.data_ptr<float>();
  float *UU = U.data_ptr<float>(), *AA = A.data_ptr<float>();
  at::parallel_for(0, N, 256, [&](int64_t b, int64_t e) {
    std::vector<float> buf(S * D);
    for (int64_t n = b; n < e; ++n) {
      tokens(T0 + n * D, NB + n * K * D, P, HE ? HE + n * D : nullptr, K, D, buf.data());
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

// Gradients of attention_forward given dU: {dt0 (N, D), dnb (N, K, D), dhe (N, D) or empty, dR (N, H, D)}.
// (d pos = dnb summed over points, left to the caller.)
std::vector<at::Tensor> attention_backward(at::Tensor gU, at::Tensor t0, at::Tensor nb, at::Tensor pos,
                                           at::Tensor he, at::Tensor R, at::Tensor A) {
  gU = gU.contiguous();
  check(gU, 3, "gU");
  check(A, 3, "att");
  const int64_t N = t0.size(0), D = t0.size(1), K = nb.size(1), H = R.size(1), S = K + 1;
  const bool has_he = he.numel() > 0;
  auto dt0 = at::empty_like(t0), dnb = at::empty_like(nb), dR = at::empty_like(R);
  auto dhe = has_he ? at::empty_like(he) : at::empty({0}, t0.options());
  const float *T0 = t0.data_ptr<float>(), *NB = nb.data_ptr<float>(), *P = pos.data_ptr<float>();
  const float *HE = has_he ? he.data_ptr<float>() : nullptr, *RR = R.data_ptr<float>();
  const float *GU = gU.data_ptr<float>(), *AA = A.data_ptr<float>();
  float *DT0 = dt0.data_ptr<float>(), *DNB = dnb.data_ptr<float>(), *DR = dR.data_ptr<float>();
  float* DHE = has_he ? dhe.data_ptr<float>() : nullptr;
  at::parallel_for(0, N, 256, [&](int64_t b, int64_t e) {
    std::vector<float> buf(S * D), dtok(S * D), ga(S);
    for (int64_t n = b; n < e; ++n) {
      tokens(T0 + n * D, NB + n * K * D, P, HE ? HE + n * D : nullptr, K, D, buf.data());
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
          const float* __restrict__ t = buf.data() + j * D;
          float* __restrict__ dt = dtok.data() + j * D;
#pragma omp simd
          for (int64_t d = 0; d < D; ++d) {
            dt[d] += aj * g[d] + gs * r[d];
            dr[d] += gs * t[d];
          }
        }
      }
      for (int64_t d = 0; d < D; ++d) DT0[n * D + d] = dtok[d];
      float* dh = DHE ? DHE + n * D : nullptr;
      if (dh != nullptr)
        for (int64_t d = 0; d < D; ++d) dh[d] = 0.0f;
      for (int64_t j = 0; j < K; ++j) {
        const float* src = dtok.data() + (j + 1) * D;
        float* dst = DNB + (n * K + j) * D;
        for (int64_t d = 0; d < D; ++d) dst[d] = src[d];
        if (dh != nullptr)
          for (int64_t d = 0; d < D; ++d) dh[d] += src[d];
      }
    }
  });
  return {dt0, dnb, dhe, dR};
}
