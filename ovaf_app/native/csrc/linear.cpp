// CPU kernel of a linear layer applied to a few rows: y = x W^T + b for the text model's tokens (its reference is
// torch.nn.functional.linear, which ovaf_app/perception/linear.py falls back to).
//
// An instruction is about 8 tokens, so each of the text model's products is (8, 384) x (384, 384 or 1536): bound
// by reading the weights, which BLAS's small-row products read at a fraction of memory speed. Here the weights
// are repacked once into panels of P = 16 output columns, stored input-major ((k, P) per panel, contiguous), so
// a panel streams through once while its k x P block stays in cache for every group of T token rows.
// Each output element is one sequential sum over the k inputs, then the bias: its rounding depends neither on
// the thread count (panels are whole work items) nor on how many rows are in the call or where a row sits in it.
// The vector path (AVX2 + FMA, 256-bit; also what x86-64-v4 builds run, so their results are the same as
// x86-64-v3's) fuses each multiply-add; the portable loop multiplies and adds (two roundings).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define OVAF_LINEAR_VEC 1
#endif

namespace {

constexpr int64_t P = 16;  // output columns per panel: two 8-lane vectors
constexpr int64_t T = 6;   // token rows per pass over a panel: 6 x 2 accumulators + 2 weights + 1 broadcast <= 16 ymm

// Rows [0, R) of x (row stride k) times one panel (k, P): R x P sums into out (row stride P).
template <int R>
inline void panel_rows(const float* __restrict__ x, int64_t k, const float* __restrict__ panel,
                       float* __restrict__ out) {
#ifdef OVAF_LINEAR_VEC
  __m256 acc[R][2];
  for (int r = 0; r < R; ++r) acc[r][0] = acc[r][1] = _mm256_setzero_ps();
  for (int64_t i = 0; i < k; ++i) {
    const __m256 w0 = _mm256_loadu_ps(panel + i * P), w1 = _mm256_loadu_ps(panel + i * P + 8);
    for (int r = 0; r < R; ++r) {
      const __m256 xb = _mm256_broadcast_ss(x + r * k + i);
      acc[r][0] = _mm256_fmadd_ps(xb, w0, acc[r][0]);
      acc[r][1] = _mm256_fmadd_ps(xb, w1, acc[r][1]);
    }
  }
  for (int r = 0; r < R; ++r) {
    _mm256_storeu_ps(out + r * P, acc[r][0]);
    _mm256_storeu_ps(out + r * P + 8, acc[r][1]);
  }
#else
  float acc[R][P] = {};
  for (int64_t i = 0; i < k; ++i)
    for (int r = 0; r < R; ++r) {
      const float xv = x[r * k + i];
      for (int64_t c = 0; c < P; ++c) acc[r][c] += xv * panel[i * P + c];
    }
  for (int r = 0; r < R; ++r)
    for (int64_t c = 0; c < P; ++c) out[r * P + c] = acc[r][c];
#endif
}

void panel_block(int rows, const float* x, int64_t k, const float* panel, float* out) {
  switch (rows) {
    case 6: panel_rows<6>(x, k, panel, out); break;
    case 5: panel_rows<5>(x, k, panel, out); break;
    case 4: panel_rows<4>(x, k, panel, out); break;
    case 3: panel_rows<3>(x, k, panel, out); break;
    case 2: panel_rows<2>(x, k, panel, out); break;
    default: panel_rows<1>(x, k, panel, out); break;
  }
}

}  // namespace

// The panel width the packed layout uses (the same in every build).
int64_t linear_panel_width() { return P; }

// weight: (n, k) float32, as nn.Linear stores it. -> (ceil(n / P), k, P) float32 panels, columns past n zero.
at::Tensor pack_linear_weight(at::Tensor weight) {
  TORCH_CHECK(weight.device().is_cpu() && weight.scalar_type() == at::kFloat && weight.dim() == 2,
              "pack_linear_weight: weight must be a CPU float32 (n, k) matrix");
  const at::Tensor w = weight.contiguous();
  const int64_t n = w.size(0), k = w.size(1), panels = (n + P - 1) / P;
  at::Tensor packed = at::zeros({panels, k, P}, at::kFloat);
  const float* src = w.data_ptr<float>();
  float* dst = packed.data_ptr<float>();
  for (int64_t p = 0; p < panels; ++p)
    for (int64_t c = 0; c < P && p * P + c < n; ++c)
      for (int64_t i = 0; i < k; ++i) dst[(p * k + i) * P + c] = src[(p * P + c) * k + i];
  return packed;
}

// x: (m, k) float32; packed: pack_linear_weight's panels of an (n, k) weight; bias: (n,) float32 or empty.
// -> (m, n) float32, x W^T + b.
at::Tensor packed_linear(at::Tensor x, at::Tensor packed, at::Tensor bias, int64_t n) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == at::kFloat && x.dim() == 2,
              "packed_linear: x must be a CPU float32 (m, k) matrix");
  TORCH_CHECK(packed.device().is_cpu() && packed.scalar_type() == at::kFloat && packed.dim() == 3 &&
                  packed.is_contiguous() && packed.size(2) == P && packed.size(1) == x.size(1) &&
                  packed.size(0) == (n + P - 1) / P && n > 0,
              "packed_linear: packed must be pack_linear_weight's panels of an (n, k) weight with k = x.size(1)");
  TORCH_CHECK(bias.numel() == 0 || (bias.device().is_cpu() && bias.scalar_type() == at::kFloat && bias.dim() == 1 &&
                                    bias.size(0) == n),
              "packed_linear: bias must be empty or a CPU float32 (n,) vector");
  const at::Tensor xc = x.contiguous();
  const at::Tensor bc = bias.contiguous();
  const int64_t m = xc.size(0), k = xc.size(1), panels = packed.size(0);
  at::Tensor y = at::empty({m, n}, at::kFloat);
  if (m == 0) return y;
  const float* X = xc.data_ptr<float>();
  const float* W = packed.data_ptr<float>();
  const float* B = bc.numel() ? bc.data_ptr<float>() : nullptr;
  float* Y = y.data_ptr<float>();
  at::parallel_for(0, panels, 4, [&](int64_t a, int64_t b) {
    alignas(32) float block[T * P];
    for (int64_t p = a; p < b; ++p) {
      const float* panel = W + p * k * P;
      const int64_t c0 = p * P, cols = std::min<int64_t>(P, n - c0);
      for (int64_t r0 = 0; r0 < m; r0 += T) {
        const int rows = static_cast<int>(std::min<int64_t>(T, m - r0));
        panel_block(rows, X + r0 * k, k, panel, block);
        for (int r = 0; r < rows; ++r) {
          float* yr = Y + (r0 + r) * n + c0;
          for (int64_t c = 0; c < cols; ++c) yr[c] = B ? block[r * P + c] + B[c0 + c] : block[r * P + c];
        }
      }
    }
  });
  return y;
}
