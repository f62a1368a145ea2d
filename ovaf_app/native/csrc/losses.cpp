// CPU kernel of the grouped InfoNCE (ovaf_app/field/losses.py: info_nce_torch is the reference).
//
// From point-label cosines cos (n, U), each point's label column y (n,), the logit scale s and weights w:
//   S = s cos;  row_i = logsumexp_c(S_ic + b_ic) - S_iy,  b_ic = log n_c (c != y_i), 0 (c = y_i)
//   col_i = logaddexp(S_iy, lz_y) - S_iy,  lz_c = logsumexp over points j with y_j != c of S_jc
//   loss = mean_i w_i row_i            (asymmetric)   or   mean_i w_i (row_i + col_i) / 2   (symmetric)
// Every exponential is E = exp(S - s) (S <= s since cos <= 1; the caller keeps s <= 40 so E never
// underflows), computed once with a vectorisable exp; rows, columns and gradients are sums and ratios
// of E. The forward also returns dloss/dcos and dloss/ds (as a fused cross-entropy does), so the
// backward only scales them. Column sums use partials per fixed chunk of rows merged in chunk order (the
// same sums whatever the thread count).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <bit>
#include <vector>

namespace {

constexpr int64_t kChunk = 1024;  // rows per partial column sum

// exp(x) for x in [-87, 0] (Cephes' expf polynomial, ~1 ulp), written so loops over it vectorise.
inline float exp_neg(float x) {
  x = x < -87.0f ? -87.0f : x;
  const float k = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;  // round to nearest
  const float r = x - k * 0.693359375f - k * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  return p * std::bit_cast<float>((static_cast<int32_t>(k) + 127) << 23);
}

}  // namespace

// -> {loss (), dcos (n, U), dscale ()}
std::vector<at::Tensor> info_nce_forward(at::Tensor cos, at::Tensor inv, double scale, at::Tensor weights,
                                         bool symmetric) {
  TORCH_CHECK(cos.device().is_cpu() && cos.scalar_type() == at::kFloat && cos.dim() == 2, "cos: CPU float32 (n, U)");
  TORCH_CHECK(scale > 0.0 && scale <= 40.0, "info_nce kernel: logit scale must be in (0, 40]");
  cos = cos.contiguous();
  inv = inv.to(at::kLong).contiguous();
  const int64_t n = cos.size(0), U = cos.size(1);
  TORCH_CHECK(inv.numel() == n && n > 0 && U > 0, "bad InfoNCE shapes");
  const bool has_w = weights.numel() > 0;
  at::Tensor w = has_w ? weights.to(at::kFloat).contiguous() : weights;
  const float* C = cos.data_ptr<float>();
  const int64_t* Y = inv.data_ptr<int64_t>();
  const float* W = has_w ? w.data_ptr<float>() : nullptr;
  const float sc = static_cast<float>(scale);
  const float inv_n = 1.0f / static_cast<float>(n), half = symmetric ? 0.5f : 1.0f;

  std::vector<float> count(U, 0.0f), coef(n);
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(Y[i] >= 0 && Y[i] < U, "label column out of range");
    count[Y[i]] += 1.0f;
    coef[i] = (W ? W[i] : 1.0f) * inv_n * half;
  }

  auto G = at::empty({n, U}, cos.options());
  float* __restrict__ E = G.data_ptr<float>();  // E first, overwritten by the gradient row by row
  std::vector<float> row(n), eown(n);
  // Column sums of E over points of other labels (= all points minus the label's own points).
  // Fixed chunks of kChunk rows (not one per thread): partial sums merge in chunk order, so the result does
  // not depend on the thread count.
  const int64_t chunk = kChunk;
  const int64_t T = std::max<int64_t>(1, (n + chunk - 1) / chunk);
  std::vector<float> part(T * U, 0.0f), own(T * U, 0.0f);
  at::parallel_for(0, T, 1, [&](int64_t tb, int64_t te) {
    std::vector<float> cnt(count);  // this thread's copy: the own label's entry is set to 1 per row
    for (int64_t t = tb; t < te; ++t) {
      float* __restrict__ ps = part.data() + t * U;
      float* __restrict__ po = own.data() + t * U;
      for (int64_t i = t * chunk; i < std::min(n, (t + 1) * chunk); ++i) {
        const float* __restrict__ ci = C + i * U;
        float* __restrict__ ei = E + i * U;
#pragma omp simd
        for (int64_t c = 0; c < U; ++c) ei[c] = exp_neg(sc * ci[c] - sc);
#pragma omp simd
        for (int64_t c = 0; c < U; ++c) ps[c] += ei[c];
        po[Y[i]] += ei[Y[i]];
        eown[i] = ei[Y[i]];
        // Row: Z = sum_c E_ic n_c, with the own label counted once.
        const int64_t y = Y[i];
        float* __restrict__ cn = cnt.data();
        cn[y] = 1.0f;
        float z = 0.0f;
#pragma omp simd reduction(+ : z)
        for (int64_t c = 0; c < U; ++c) z += ei[c] * cn[c];
        row[i] = std::log(z) - std::log(eown[i]);  // = logsumexp(S + b) - S_iy (the shifts cancel)
        const float k = coef[i] / z;
#pragma omp simd
        for (int64_t c = 0; c < U; ++c) ei[c] *= k * cn[c];  // coef * softmax (own fixed below)
        ei[y] = coef[i] * (eown[i] / z - 1.0f);
        cn[y] = count[y];
      }
    }
  });
  std::vector<float> colsum(U, 0.0f), acoef(U, 0.0f);
  for (int64_t t = 0; t < T; ++t)
    for (int64_t c = 0; c < U; ++c) colsum[c] += part[t * U + c] - own[t * U + c];
  double total = 0.0;
  if (symmetric) {
    // col_i = log((E_iy + colsum_y) / E_iy); sigma_i = E_iy / (E_iy + colsum_y);
    // dcol/dS_iy = sigma - 1, dcol/dS_jc (y_j != c, y_i = c) = (1 - sigma_i) E_jc / colsum_c.
    std::vector<float> sig(n);
    for (int64_t i = 0; i < n; ++i) {
      const float cs = colsum[Y[i]];
      sig[i] = cs > 0.0f ? eown[i] / (eown[i] + cs) : 1.0f;
      const float col = cs > 0.0f ? std::log(eown[i] + cs) - std::log(eown[i]) : 0.0f;
      total += static_cast<double>(coef[i]) * (row[i] + col);
      if (cs > 0.0f) acoef[Y[i]] += coef[i] * (1.0f - sig[i]) / cs;
    }
    // The row pass overwrote E with the row gradient: recover E_jc from the cosines for the column term.
    at::parallel_for(0, n, 512, [&](int64_t b, int64_t e) {
      std::vector<float> tmp(U);
      for (int64_t i = b; i < e; ++i) {
        const int64_t y = Y[i];
        const float* __restrict__ ci = C + i * U;
        float* __restrict__ gi = E + i * U;
        float* __restrict__ tp = tmp.data();
#pragma omp simd
        for (int64_t c = 0; c < U; ++c) tp[c] = exp_neg(sc * ci[c] - sc);
        const float keep = gi[y];
        const float* __restrict__ ac = acoef.data();
#pragma omp simd
        for (int64_t c = 0; c < U; ++c) gi[c] += ac[c] * tp[c];
        gi[y] = keep + coef[i] * (sig[i] - 1.0f);
      }
    });
  } else {
    for (int64_t i = 0; i < n; ++i) total += static_cast<double>(coef[i]) * row[i];
  }
  // dS -> dcos (times s) and ds = sum dS * cos.
  std::vector<double> dsp(T, 0.0);
  at::parallel_for(0, T, 1, [&](int64_t tb, int64_t te) {
    for (int64_t t = tb; t < te; ++t) {
      const int64_t j0 = t * chunk * U, j1 = std::min(n, (t + 1) * chunk) * U;
      float acc = 0.0f;
      for (int64_t j = j0; j < j1; j += U) {  // per row in float, rows summed in double
        acc = 0.0f;
#pragma omp simd reduction(+ : acc)
        for (int64_t c = 0; c < U; ++c) {
          acc += E[j + c] * C[j + c];
          E[j + c] *= sc;
        }
        dsp[t] += acc;
      }
    }
  });
  double ds = 0.0;
  for (int64_t t = 0; t < T; ++t) ds += dsp[t];
  return {at::scalar_tensor(total, cos.options()), G, at::scalar_tensor(ds, cos.options())};
}
