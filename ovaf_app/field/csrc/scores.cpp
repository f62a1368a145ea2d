// CPU kernel of the query's scoring pass (ovaf_app/query/engine.py: QueryEngine._torch_scores is the reference).
//
// A head's half-precision coefficient matrix C (n, k) times m query vectors Q (m, k) already projected onto the
// head's basis: the cosines C Q^T (n, m). The pass is bound by reading C: torch's half-precision mat-vec
// converts elements at ~3.5 GB/s on one core, while F16C / AVX-512 conversion in registers keeps up with
// memory, so the float32 copy of the coefficients the torch path reads fast is not needed either. Each row is
// loaded and converted once for all m queries; dot products accumulate in float32 (vector lanes, then a
// horizontal sum). The portable path (no F16C, or k not a multiple of the vector width) gives the same values
// up to float rounding.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__AVX512F__) || defined(__F16C__)
#include <immintrin.h>
#endif

namespace {

// Horizontal sum of a vector.
#if defined(__AVX512F__)
inline float hsum(__m512 a) { return _mm512_reduce_add_ps(a); }
#elif defined(__F16C__) && defined(__AVX2__) && defined(__FMA__)
inline float hsum(__m256 a) {
  const __m128 h = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps(a, 1));
  const __m128 h2 = _mm_add_ps(h, _mm_movehl_ps(h, h));
  return _mm_cvtss_f32(_mm_add_ss(h2, _mm_shuffle_ps(h2, h2, 1)));
}
#endif

inline float half_to_float(uint16_t bits) {
  c10::Half v;
  std::memcpy(&v, &bits, sizeof v);
  return static_cast<float>(v);
}

#if defined(__AVX512F__)
using Vec = __m512;
constexpr int64_t L = 16;
inline Vec load_half(const uint16_t* p) { return _mm512_cvtph_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p))); }
inline Vec load(const float* p) { return _mm512_loadu_ps(p); }
inline Vec mul(Vec a, Vec b) { return _mm512_mul_ps(a, b); }
inline Vec fma(Vec a, Vec b, Vec c) { return _mm512_fmadd_ps(a, b, c); }
#define OVAF_VEC 1
#elif defined(__F16C__) && defined(__AVX2__) && defined(__FMA__)
using Vec = __m256;
constexpr int64_t L = 8;
inline Vec load_half(const uint16_t* p) { return _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))); }
inline Vec load(const float* p) { return _mm256_loadu_ps(p); }
inline Vec mul(Vec a, Vec b) { return _mm256_mul_ps(a, b); }
inline Vec fma(Vec a, Vec b, Vec c) { return _mm256_fmadd_ps(a, b, c); }
#define OVAF_VEC 1
#endif

#ifdef OVAF_VEC
// Rows [a, b) with k = NC * L: each row is loaded and converted once (NC registers) for all m queries.
template <int NC>
void rows_vec(const uint16_t* __restrict__ C, const float* __restrict__ Q, float* __restrict__ O, int64_t a,
              int64_t b, int64_t m) {
  constexpr int64_t k = NC * L;
  for (int64_t i = a; i < b; ++i) {
    Vec x[NC];
    for (int c = 0; c < NC; ++c) x[c] = load_half(C + i * k + c * L);
    for (int64_t j = 0; j < m; ++j) {
      Vec acc = mul(x[0], load(Q + j * k));
      for (int c = 1; c < NC; ++c) acc = fma(x[c], load(Q + j * k + c * L), acc);
      O[i * m + j] = hsum(acc);
    }
  }
}
#endif

// O[i, j] = C[i, :] . Q[j, :] for rows [a, b).
void matvec_rows(const uint16_t* __restrict__ C, const float* __restrict__ Q, float* __restrict__ O, int64_t a,
                 int64_t b, int64_t k, int64_t m) {
#ifdef OVAF_VEC
  switch (k % L == 0 ? k / L : 0) {
    case 1: return rows_vec<1>(C, Q, O, a, b, m);
    case 2: return rows_vec<2>(C, Q, O, a, b, m);
    case 3: return rows_vec<3>(C, Q, O, a, b, m);
    case 4: return rows_vec<4>(C, Q, O, a, b, m);
    case 6: return rows_vec<6>(C, Q, O, a, b, m);
    case 8: return rows_vec<8>(C, Q, O, a, b, m);
    default: break;
  }
#endif
  for (int64_t i = a; i < b; ++i)  // other k, or no F16C: the portable path
    for (int64_t j = 0; j < m; ++j) {
      float s = 0.0f;
      for (int64_t c = 0; c < k; ++c) s += half_to_float(C[i * k + c]) * Q[j * k + c];
      O[i * m + j] = s;
    }
}

}  // namespace

// coef: (n, k) float16, contiguous; queries: (m, k) float32. -> (n, m) float32 cosines C Q^T.
at::Tensor half_matvec(at::Tensor coef, at::Tensor queries) {
  TORCH_CHECK(coef.device().is_cpu() && coef.scalar_type() == at::kHalf && coef.dim() == 2 && coef.is_contiguous(),
              "half_matvec: coefficients must be a contiguous CPU float16 (n, k) matrix");
  queries = queries.to(at::kFloat).contiguous();
  TORCH_CHECK(queries.dim() == 2 && queries.size(1) == coef.size(1), "half_matvec: queries must be (m, k)");
  const int64_t n = coef.size(0), k = coef.size(1), m = queries.size(0);
  at::Tensor out = at::empty({n, m}, at::kFloat);
  const uint16_t* C = reinterpret_cast<const uint16_t*>(coef.data_ptr<at::Half>());
  const float* Q = queries.data_ptr<float>();
  float* O = out.data_ptr<float>();
  at::parallel_for(0, n, 32768, [&](int64_t a, int64_t b) { matvec_rows(C, Q, O, a, b, k, m); });
  return out;
}
