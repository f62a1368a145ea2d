// CPU kernels of a query: the scoring pass (the torch path of ovaf_app/query/engine.py QueryEngine._head_scores is
// its reference) and the threshold's score histogram (query/threshold.py's numpy bincount is its reference).
//
// A head's half-precision coefficient matrix C (n, k) times m query vectors Q (m, k) already projected onto the
// head's basis: the cosines C Q^T (n, m). The pass is bound by reading C: torch's half-precision mat-vec
// converts elements at ~3.5 GB/s on one core, while F16C / AVX-512 conversion in registers keeps up with
// memory. Each row is loaded and converted once for all m queries; dot products accumulate in float32 (vector
// lanes, then a horizontal sum). The portable path (no F16C, or k not 1, 2, 3, 4, 6 or 8 vector widths) gives
// the same values up to float rounding, but slowly (see half_matvec_vectorised).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <string>
#include <limits>
#include <type_traits>
#include <vector>

#if defined(__AVX512F__) || defined(__F16C__) || defined(__AVX2__)
#include <immintrin.h>
#endif

namespace {

inline float half_to_float(uint16_t bits) {
  c10::Half v;
  std::memcpy(&v, &bits, sizeof v);
  return static_cast<float>(v);
}

// One block per instruction set: the vector type, its lane count, and the few operations the loops use
// (a half-precision load that converts in registers, float loads, multiply, FMA, horizontal sum).
#if defined(__AVX512F__)
using Vec = __m512;
constexpr int64_t L = 16;
inline Vec load_half(const uint16_t* p) {
  return _mm512_cvtph_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)));
}
inline Vec load(const float* p) { return _mm512_loadu_ps(p); }
inline Vec mul(Vec a, Vec b) { return _mm512_mul_ps(a, b); }
inline Vec fma(Vec a, Vec b, Vec c) { return _mm512_fmadd_ps(a, b, c); }
inline float hsum(Vec a) { return _mm512_reduce_add_ps(a); }
#define OVAF_VEC 1
#elif defined(__F16C__) && defined(__AVX2__) && defined(__FMA__)
using Vec = __m256;
constexpr int64_t L = 8;
inline Vec load_half(const uint16_t* p) {
  return _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
}
inline Vec load(const float* p) { return _mm256_loadu_ps(p); }
inline Vec mul(Vec a, Vec b) { return _mm256_mul_ps(a, b); }
inline Vec fma(Vec a, Vec b, Vec c) { return _mm256_fmadd_ps(a, b, c); }
inline float hsum(Vec a) {
  const __m128 h = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
  const __m128 h2 = _mm_add_ps(h, _mm_movehl_ps(h, h));
  return _mm_cvtss_f32(_mm_add_ss(h2, _mm_shuffle_ps(h2, h2, 1)));
}
#define OVAF_VEC 1
#endif

#ifdef OVAF_VEC
// One row's dot product with query q (k = NC * L), from the row's converted registers.
template <int NC>
inline Vec row_products(const Vec* x, const float* __restrict__ q) {
  Vec acc = mul(x[0], load(q));
  for (int c = 1; c < NC; ++c) acc = fma(x[c], load(q + c * L), acc);
  return acc;
}

#if defined(__AVX512F__)
// The 16 lane sums of v[0..15] as one vector (lane r = sum of v[r]): a transpose-and-add tree, 45 shuffles
// and adds for 16 rows instead of 16 separate horizontal sums (~8 each), which bounded the 2M-point pass.
inline __m512 sum16(const __m512* v) {
  __m512 u[4];
  for (int g = 0; g < 4; ++g) {
    const __m512* w = v + 4 * g;  // per 128-bit lane: partial sums of w[0], w[1] (t0) and w[2], w[3] (t1)
    const __m512 t0 = _mm512_add_ps(_mm512_unpacklo_ps(w[0], w[1]), _mm512_unpackhi_ps(w[0], w[1]));
    const __m512 t1 = _mm512_add_ps(_mm512_unpacklo_ps(w[2], w[3]), _mm512_unpackhi_ps(w[2], w[3]));
    const __m512d a = _mm512_castps_pd(t0), b = _mm512_castps_pd(t1);
    u[g] = _mm512_add_ps(_mm512_castpd_ps(_mm512_unpacklo_pd(a, b)), _mm512_castpd_ps(_mm512_unpackhi_pd(a, b)));
  }  // u[g]: every 128-bit lane holds that lane's sums of w[0..3]
  const __m512 w0 = _mm512_add_ps(_mm512_shuffle_f32x4(u[0], u[1], 0x88), _mm512_shuffle_f32x4(u[0], u[1], 0xDD));
  const __m512 w1 = _mm512_add_ps(_mm512_shuffle_f32x4(u[2], u[3], 0x88), _mm512_shuffle_f32x4(u[2], u[3], 0xDD));
  return _mm512_add_ps(_mm512_shuffle_f32x4(w0, w1, 0x88), _mm512_shuffle_f32x4(w0, w1, 0xDD));
}
#endif

// Rows [a, b) with k = NC * L: each row is loaded and converted once (NC registers) for all m queries.
template <int NC>
void rows_vec(const uint16_t* __restrict__ C, const float* __restrict__ Q, float* __restrict__ O, int64_t a,
              int64_t b, int64_t m) {
  constexpr int64_t k = NC * L;
  int64_t i = a;
#if defined(__AVX512F__)
  if (m == 1) {  // the interactive case: blocks of 16 rows, one tree sum per block
    // Blocks sit at multiples of 16 of the global row index, so row i is always lane i % 16 of its block
    // whatever range [a, b) a thread was given: its sum's rounding never depends on the thread count.
    for (int64_t base = a - a % 16; base < b; base += 16) {
      const int64_t lo = std::max(a, base), hi = std::min(b, base + 16);
      __m512 acc[16];
      for (int r = 0; r < 16; ++r) {
        const int64_t row = base + r;
        if (row < lo || row >= hi) {
          acc[r] = _mm512_setzero_ps();
          continue;
        }
        Vec x[NC];
        for (int c = 0; c < NC; ++c) x[c] = load_half(C + row * k + c * L);
        acc[r] = row_products<NC>(x, Q);
      }
      const __mmask16 keep = static_cast<__mmask16>(((1u << (hi - base)) - 1u) & ~((1u << (lo - base)) - 1u));
      _mm512_mask_storeu_ps(O + base, keep, sum16(acc));
    }
    return;
  }
#endif
  for (; i < b; ++i) {
    Vec x[NC];
    for (int c = 0; c < NC; ++c) x[c] = load_half(C + i * k + c * L);
    for (int64_t j = 0; j < m; ++j) O[i * m + j] = hsum(row_products<NC>(x, Q + j * k));
  }
}
#endif

// Calls f(std::integral_constant<int, N>) for k = N * Lanes with N in the one list of widths the vector paths
// are instantiated for (1, 2, 3, 4, 6, 8), and says whether it did.
template <int64_t Lanes, class F>
bool dispatch_width(int64_t k, F&& f) {
  switch (k % Lanes == 0 ? k / Lanes : 0) {
    case 1: f(std::integral_constant<int, 1>{}); return true;
    case 2: f(std::integral_constant<int, 2>{}); return true;
    case 3: f(std::integral_constant<int, 3>{}); return true;
    case 4: f(std::integral_constant<int, 4>{}); return true;
    case 6: f(std::integral_constant<int, 6>{}); return true;
    case 8: f(std::integral_constant<int, 8>{}); return true;
    default: return false;
  }
}

// The half-precision row widths k = NC * L that have a vector path.
template <class F>
bool with_vector_width(int64_t k, F&& f) {
#ifdef OVAF_VEC
  return dispatch_width<L>(k, f);
#else
  (void)k;
  (void)f;
  return false;
#endif
}

// O[i, j] = C[i, :] . Q[j, :] for rows [a, b).
void matvec_rows(const uint16_t* __restrict__ C, const float* __restrict__ Q, float* __restrict__ O, int64_t a,
                 int64_t b, int64_t k, int64_t m) {
#ifdef OVAF_VEC
  if (with_vector_width(k, [&](auto nc) { rows_vec<decltype(nc)::value>(C, Q, O, a, b, m); })) return;
#endif
  for (int64_t i = a; i < b; ++i)  // other k, or no F16C: the portable path
    for (int64_t j = 0; j < m; ++j) {
      float s = 0.0f;
      for (int64_t c = 0; c < k; ++c) s += half_to_float(C[i * k + c]) * Q[j * k + c];
      O[i * m + j] = s;
    }
}

}  // namespace

// Whether rows of k coefficients take a vector path (F16C / AVX-512 conversion in registers; k = 1, 2, 3, 4, 6
// or 8 vector widths). Otherwise each element is converted alone, which is slower than torch's float32 sgemv,
// so callers should not prefer the kernel.
bool half_matvec_vectorised(int64_t k) {
  return with_vector_width(k, [](auto) {});
}

// The vector path this build compiled: "avx512", "avx2" or "portable" (scalar loops only).
std::string vector_isa() {
#if defined(__AVX512F__)
  return "avx512";
#elif defined(OVAF_VEC)
  return "avx2";
#else
  return "portable";
#endif
}

// coef: (n, k) float16, contiguous; queries: (m, k) float32; out: (n, m) float32, contiguous (a row slice of a
// larger result is): out = C Q^T, the cosines, written in place (a streamed pass fills its result block by block
// without a copy per block).
void half_matvec_out(at::Tensor coef, at::Tensor queries, at::Tensor out) {
  TORCH_CHECK(coef.device().is_cpu() && coef.scalar_type() == at::kHalf && coef.dim() == 2 && coef.is_contiguous(),
              "half_matvec: coefficients must be a contiguous CPU float16 (n, k) matrix");
  queries = queries.to(at::kFloat).contiguous();
  TORCH_CHECK(queries.dim() == 2 && queries.size(1) == coef.size(1), "half_matvec: queries must be (m, k)");
  const int64_t n = coef.size(0), k = coef.size(1), m = queries.size(0);
  TORCH_CHECK(out.device().is_cpu() && out.scalar_type() == at::kFloat && out.dim() == 2 && out.size(0) == n &&
                  out.size(1) == m && out.is_contiguous(), "half_matvec: out must be a contiguous (n, m) float32 matrix");
  const uint16_t* C = reinterpret_cast<const uint16_t*>(coef.data_ptr<at::Half>());
  const float* Q = queries.data_ptr<float>();
  float* O = out.data_ptr<float>();
  at::parallel_for(0, n, 32768, [&](int64_t a, int64_t b) { matvec_rows(C, Q, O, a, b, k, m); });
}

// coef: (n, k) float16, contiguous; queries: (m, k) float32. -> (n, m) float32 cosines C Q^T.
at::Tensor half_matvec(at::Tensor coef, at::Tensor queries) {
  at::Tensor out = at::empty({coef.dim() == 2 ? coef.size(0) : 0, queries.dim() == 2 ? queries.size(0) : 0}, at::kFloat);
  half_matvec_out(coef, queries, out);
  return out;
}

// Quantised rows (a prepared cache of a large scene, query/prepared.py): C (n, k) int8 with a float32 scale per
// row, row i = scale[i] * C[i, :]. Each query is rounded once to int16 with a scale of its own (|q| / 32767:
// a relative error of 1.5e-5, far below the rows' own rounding), so a dot product is exact integer arithmetic:
// int8 widened to int16 and multiplied pairwise into int32 lanes (vpmaddwd), summed in any order to the same
// integer, converted and scaled once. The vector path and the portable loop therefore agree bit for bit on
// every CPU, and the pass reads 1 byte per coefficient instead of 2. Sums stay inside int32 for k <= 256
// (127 * 32767 * 256 < 2^31); longer rows are refused.
namespace {

constexpr int64_t kQuantMaxK = 256;

// The query rounded to int16: q ~ qscale * qi.
float quantise_query(const float* q, int64_t k, int16_t* qi) {
  float top = 0.0f;
  for (int64_t c = 0; c < k; ++c) top = std::max(top, std::fabs(q[c]));
  const float qscale = top > 0.0f ? top / 32767.0f : 1.0f;
  for (int64_t c = 0; c < k; ++c)
    qi[c] = static_cast<int16_t>(std::max(-32767.0f, std::min(32767.0f, std::nearbyint(q[c] / qscale))));
  return qscale;
}

#if defined(__AVX2__)
// Row i's NV * 16 coefficients widened to int16, times query qj, as 8 int32 partial sums.
template <int NV>
inline __m256i quant_row_dot(const __m256i* x, const int16_t* qj) {
  __m256i acc = _mm256_madd_epi16(x[0], _mm256_loadu_si256(reinterpret_cast<const __m256i*>(qj)));
  for (int c = 1; c < NV; ++c)
    acc = _mm256_add_epi32(acc, _mm256_madd_epi16(x[c], _mm256_loadu_si256(reinterpret_cast<const __m256i*>(qj + c * 16))));
  return acc;
}

template <int NV>
inline void quant_load(const int8_t* row, __m256i* x) {
  for (int c = 0; c < NV; ++c)
    x[c] = _mm256_cvtepi8_epi16(_mm_loadu_si128(reinterpret_cast<const __m128i*>(row + c * 16)));
}

inline int32_t hsum_epi32(__m256i acc) {
  __m128i h = _mm_add_epi32(_mm256_castsi256_si128(acc), _mm256_extracti128_si256(acc, 1));
  h = _mm_add_epi32(h, _mm_shuffle_epi32(h, 0x4E));
  h = _mm_add_epi32(h, _mm_shuffle_epi32(h, 0xB1));
  return _mm_cvtsi128_si32(h);
}

// The 8 sums of a[0..7] as one vector (lane r = sum of a[r]): a tree of horizontal adds.
inline __m256i sum8_epi32(const __m256i* a) {
  const __m256i u0 = _mm256_hadd_epi32(_mm256_hadd_epi32(a[0], a[1]), _mm256_hadd_epi32(a[2], a[3]));
  const __m256i u1 = _mm256_hadd_epi32(_mm256_hadd_epi32(a[4], a[5]), _mm256_hadd_epi32(a[6], a[7]));
  const __m128i s0 = _mm_add_epi32(_mm256_castsi256_si128(u0), _mm256_extracti128_si256(u0, 1));
  const __m128i s1 = _mm_add_epi32(_mm256_castsi256_si128(u1), _mm256_extracti128_si256(u1, 1));
  return _mm256_inserti128_si256(_mm256_castsi128_si256(s0), s1, 1);
}

template <int NV>
void quant_rows_vec(const int8_t* __restrict__ C, const float* __restrict__ S, const int16_t* __restrict__ QI,
                    const float* __restrict__ QS, float* __restrict__ O, int64_t a, int64_t b, int64_t m) {
  constexpr int64_t k = NV * 16;
  int64_t i = a;
  if (m == 1) {  // the interactive case: 8 rows at a time, one reduction tree and one scaled store per 8
    const __m256 qs = _mm256_set1_ps(QS[0]);
    for (; i + 8 <= b; i += 8) {
      __m256i acc[8];
      for (int r = 0; r < 8; ++r) {
        __m256i x[NV];
        quant_load<NV>(C + (i + r) * k, x);
        acc[r] = quant_row_dot<NV>(x, QI);
      }
      const __m256 dot = _mm256_cvtepi32_ps(sum8_epi32(acc));
      _mm256_storeu_ps(O + i, _mm256_mul_ps(dot, _mm256_mul_ps(_mm256_loadu_ps(S + i), qs)));
    }
  }
  for (; i < b; ++i) {
    __m256i x[NV];
    quant_load<NV>(C + i * k, x);
    for (int64_t j = 0; j < m; ++j)
      O[i * m + j] = static_cast<float>(hsum_epi32(quant_row_dot<NV>(x, QI + j * k))) * (S[i] * QS[j]);
  }
}
#endif

// The quantised row widths k = NV * 16 that have a vector path.
template <class F>
bool with_quant_width(int64_t k, F&& f) {
#if defined(__AVX2__)
  return dispatch_width<16>(k, f);
#else
  (void)k;
  (void)f;
  return false;
#endif
}

void quant_rows(const int8_t* __restrict__ C, const float* __restrict__ S, const int16_t* __restrict__ QI,
                const float* __restrict__ QS, float* __restrict__ O, int64_t a, int64_t b, int64_t k, int64_t m) {
#if defined(__AVX2__)
  if (with_quant_width(k, [&](auto nv) { quant_rows_vec<decltype(nv)::value>(C, S, QI, QS, O, a, b, m); })) return;
#endif
  for (int64_t i = a; i < b; ++i)  // the portable loop: the same integers, the same final rounding
    for (int64_t j = 0; j < m; ++j) {
      int32_t acc = 0;
      for (int64_t c = 0; c < k; ++c) acc += static_cast<int32_t>(C[i * k + c]) * static_cast<int32_t>(QI[j * k + c]);
      O[i * m + j] = static_cast<float>(acc) * (S[i] * QS[j]);
    }
}

}  // namespace

// Whether this build has the vector path for quantised rows of k coefficients (AVX2; k = 16, 32, 48, 64, 96, 128).
bool quant_matvec_vectorised(int64_t k) {
  return with_quant_width(k, [](auto) {});
}

// coef: (n, k) int8, contiguous; scale: (n,) float32; queries: (m, k) float32; out: (n, m) float32, contiguous.
// out = (scale * C) Q^T, with each query rounded to int16 (above).
void quant_matvec_out(at::Tensor coef, at::Tensor scale, at::Tensor queries, at::Tensor out) {
  TORCH_CHECK(coef.device().is_cpu() && coef.scalar_type() == at::kChar && coef.dim() == 2 && coef.is_contiguous(),
              "quant_matvec: coefficients must be a contiguous CPU int8 (n, k) matrix");
  const int64_t n = coef.size(0), k = coef.size(1);
  TORCH_CHECK(k > 0 && k <= kQuantMaxK, "quant_matvec: rows of 1 to 256 coefficients");
  TORCH_CHECK(scale.device().is_cpu() && scale.scalar_type() == at::kFloat && scale.dim() == 1 && scale.size(0) == n &&
                  scale.is_contiguous(), "quant_matvec: scale must be a contiguous (n,) float32 vector");
  queries = queries.to(at::kFloat).contiguous();
  TORCH_CHECK(queries.dim() == 2 && queries.size(1) == k, "quant_matvec: queries must be (m, k)");
  const int64_t m = queries.size(0);
  TORCH_CHECK(out.device().is_cpu() && out.scalar_type() == at::kFloat && out.dim() == 2 && out.size(0) == n &&
                  out.size(1) == m && out.is_contiguous(), "quant_matvec: out must be a contiguous (n, m) float32 matrix");
  std::vector<int16_t> qi(m * k);
  std::vector<float> qs(m);
  for (int64_t j = 0; j < m; ++j) qs[j] = quantise_query(queries.data_ptr<float>() + j * k, k, qi.data() + j * k);
  const int8_t* C = coef.data_ptr<int8_t>();
  const float* S = scale.data_ptr<float>();
  float* O = out.data_ptr<float>();
  at::parallel_for(0, n, 32768, [&](int64_t a, int64_t b) { quant_rows(C, S, qi.data(), qs.data(), O, a, b, k, m); });
}

// Histogram of the finite scores over [min, max] of the finite scores, `bins` equal bins, with the index
// arithmetic of query/threshold.py's numpy reference (float32 (s - lo) * float32(bins / (hi - lo)), truncated,
// the maximum in the last bin), so both give the same counts. Two passes over the scores and no (N,) temporaries.
namespace {

// Finite minimum and maximum of s[a, b) (v - v is 0 for finite v and NaN for NaN / inf: a test that vectorises).
void range_min_max(const float* s, int64_t a, int64_t b, float& lo_out, float& hi_out) {
  float lo = std::numeric_limits<float>::infinity(), hi = -lo;
  int64_t i0 = a;
#if defined(__AVX512F__)
  __m512 vlo = _mm512_set1_ps(lo), vhi = _mm512_set1_ps(hi);
  for (; i0 + 16 <= b; i0 += 16) {
    const __m512 v = _mm512_loadu_ps(s + i0);
    const __mmask16 ok = _mm512_cmp_ps_mask(_mm512_sub_ps(v, v), _mm512_setzero_ps(), _CMP_EQ_OQ);
    vlo = _mm512_mask_min_ps(vlo, ok, vlo, v);
    vhi = _mm512_mask_max_ps(vhi, ok, vhi, v);
  }
  lo = _mm512_reduce_min_ps(vlo);
  hi = _mm512_reduce_max_ps(vhi);
#elif defined(OVAF_VEC)
  __m256 vlo = _mm256_set1_ps(lo), vhi = _mm256_set1_ps(hi);
  for (; i0 + 8 <= b; i0 += 8) {
    const __m256 v = _mm256_loadu_ps(s + i0);
    const __m256 ok = _mm256_cmp_ps(_mm256_sub_ps(v, v), _mm256_setzero_ps(), _CMP_EQ_OQ);
    vlo = _mm256_blendv_ps(vlo, _mm256_min_ps(vlo, v), ok);
    vhi = _mm256_blendv_ps(vhi, _mm256_max_ps(vhi, v), ok);
  }
  alignas(32) float l8[8], h8[8];
  _mm256_store_ps(l8, vlo);
  _mm256_store_ps(h8, vhi);
  for (int r = 0; r < 8; ++r) {
    lo = std::min(lo, l8[r]);
    hi = std::max(hi, h8[r]);
  }
#endif
  for (int64_t i = i0; i < b; ++i) {
    const float v = s[i];
    const bool ok = (v - v) == 0.0f;
    lo = ok && v < lo ? v : lo;
    hi = ok && v > hi ? v : hi;
  }
  lo_out = lo;
  hi_out = hi;
}

// The increments for N bin indices, spread over the 4 sub-histograms in turn.
template <int N>
inline void count_lanes(const int32_t* idx, int64_t* h, int64_t stride) {
  for (int r = 0; r < N; r += 4) {
    ++h[idx[r]];
    ++h[stride + idx[r + 1]];
    ++h[2 * stride + idx[r + 2]];
    ++h[3 * stride + idx[r + 3]];
  }
}

// Counts of s[a, b) into h (4 interleaved sub-histograms of `bins` + 1 entries: scores cluster, so consecutive
// points often hit the same bin, and one counter array would serialise on that store-to-load dependency; entry
// `bins` collects non-finite scores).
void range_counts(const float* s, int64_t a, int64_t b, float lo, float scale, int64_t bins, int64_t* h) {
  const int64_t last = bins - 1, stride = bins + 1;
  auto bin = [&](float v) -> int64_t {
    if (!((v - v) == 0.0f)) return bins;
    const int64_t k = static_cast<int64_t>(static_cast<int32_t>((v - lo) * scale));
    return k < last ? k : last;
  };
  int64_t i = a;
#if defined(__AVX512F__)
  const __m512 vlo0 = _mm512_set1_ps(lo), vscale = _mm512_set1_ps(scale);
  const __m512i vlast = _mm512_set1_epi32(static_cast<int32_t>(last)), vbad = _mm512_set1_epi32(static_cast<int32_t>(bins));
  alignas(64) int32_t idx[16];
  for (; i + 16 <= b; i += 16) {  // 16 bin indices at once, then the (scalar) increments
    const __m512 v = _mm512_loadu_ps(s + i);
    const __mmask16 ok = _mm512_cmp_ps_mask(_mm512_sub_ps(v, v), _mm512_setzero_ps(), _CMP_EQ_OQ);
    __m512i k = _mm512_cvttps_epi32(_mm512_mul_ps(_mm512_sub_ps(v, vlo0), vscale));
    k = _mm512_mask_blend_epi32(ok, vbad, _mm512_min_epi32(k, vlast));
    _mm512_store_si512(reinterpret_cast<__m512i*>(idx), k);
    count_lanes<16>(idx, h, stride);
  }
#elif defined(OVAF_VEC)
  const __m256 vlo0 = _mm256_set1_ps(lo), vscale = _mm256_set1_ps(scale);
  const __m256i vlast = _mm256_set1_epi32(static_cast<int32_t>(last)), vbad = _mm256_set1_epi32(static_cast<int32_t>(bins));
  alignas(32) int32_t idx[8];
  for (; i + 8 <= b; i += 8) {  // 8 bin indices at once, then the (scalar) increments
    const __m256 v = _mm256_loadu_ps(s + i);
    const __m256 ok = _mm256_cmp_ps(_mm256_sub_ps(v, v), _mm256_setzero_ps(), _CMP_EQ_OQ);
    const __m256i k = _mm256_min_epi32(_mm256_cvttps_epi32(_mm256_mul_ps(_mm256_sub_ps(v, vlo0), vscale)), vlast);
    _mm256_store_si256(reinterpret_cast<__m256i*>(idx), _mm256_blendv_epi8(vbad, k, _mm256_castps_si256(ok)));
    count_lanes<8>(idx, h, stride);
  }
#endif
  for (; i + 4 <= b; i += 4) {
    ++h[bin(s[i])];
    ++h[stride + bin(s[i + 1])];
    ++h[2 * stride + bin(s[i + 2])];
    ++h[3 * stride + bin(s[i + 3])];
  }
  for (; i < b; ++i) ++h[bin(s[i])];
}

constexpr int64_t kHistChunk = 1 << 18;  // fixed chunks (not per thread): the same work split at any thread count

}  // namespace

// -> {counts (bins,) int64, lo_hi (2,) float64}; no finite score: zero counts and lo > hi. Chunks of kHistChunk
// scores run on torch's threads; minima, maxima and integer counts merge exactly, so the result does not depend
// on the thread count.
std::vector<at::Tensor> score_histogram(at::Tensor scores, int64_t bins) {
  TORCH_CHECK(scores.device().is_cpu() && scores.scalar_type() == at::kFloat && scores.dim() == 1 &&
                  scores.is_contiguous(), "score_histogram: scores must be a contiguous CPU float32 vector");
  TORCH_CHECK(bins > 0, "score_histogram: bins must be positive");
  const float* s = scores.data_ptr<float>();
  const int64_t n = scores.numel();
  const int64_t chunks = std::max<int64_t>(1, (n + kHistChunk - 1) / kHistChunk);
  std::vector<float> los(chunks), his(chunks);
  at::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c)
      range_min_max(s, c * kHistChunk, std::min(n, (c + 1) * kHistChunk), los[c], his[c]);
  });
  float lo = std::numeric_limits<float>::infinity(), hi = -lo;
  for (int64_t c = 0; c < chunks; ++c) {
    lo = std::min(lo, los[c]);
    hi = std::max(hi, his[c]);
  }
  at::Tensor counts = at::zeros({bins}, at::kLong);
  at::Tensor range = at::empty({2}, at::kDouble);
  range.data_ptr<double>()[0] = lo;
  range.data_ptr<double>()[1] = hi;
  if (!(lo <= hi)) return {counts, range};
  const double top = hi <= lo ? static_cast<double>(lo) + 1e-6 : static_cast<double>(hi);
  const float scale = static_cast<float>(static_cast<double>(bins) / (top - static_cast<double>(lo)));
  const int64_t stride = bins + 1;
  std::vector<int64_t> sub(chunks * 4 * stride, 0);
  at::parallel_for(0, chunks, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c)
      range_counts(s, c * kHistChunk, std::min(n, (c + 1) * kHistChunk), lo, scale, bins, sub.data() + c * 4 * stride);
  });
  int64_t* out = counts.data_ptr<int64_t>();
  for (int64_t c = 0; c < chunks; ++c) {
    const int64_t* h = sub.data() + c * 4 * stride;
    for (int64_t j = 0; j < bins; ++j) out[j] += h[j] + h[stride + j] + h[2 * stride + j] + h[3 * stride + j];
  }
  return {counts, range};
}
