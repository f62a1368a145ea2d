// CPU kernels of the multiresolution hash encoding (ovaf_app/native builds them; this file also
// holds the module's bindings, for the other files' kernels too).
//
// The same maths as HashGrid.corners/forward in hashgrid.py (which stays the reference and the CUDA path):
// per level a corner lattice of resolution R, dense rows x + y(R+1) + z(R+1)^2 where they fit, else the
// hash (x*1 ^ y*2654435761 ^ z*805459861) & (2^T - 1); corner c = 4bz + 2by + bx; weights (wz*wy)*wx.
// Fusing corner maths, gather and weighted sum per point avoids the (N, L, 8, F) temporaries of the
// tensor version; the backward sorts each level's corner entries by row and sums them (level_gradient):
// levels own disjoint row ranges, so threads split by level and never race (deterministic, no atomics).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cstring>
#include <mutex>
#include <type_traits>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

struct Level {
  float res;        // R as float (the reference multiplies in float32)
  int64_t stride1;  // R + 1
  int64_t stride2;  // (R + 1)^2
  int64_t offset;   // first table row of the level
  bool dense;
};

struct Grid {
  float lo[3];
  float ext[3];
  uint32_t mask;
  std::vector<Level> levels;
};

Grid make_grid(const torch::Tensor& lo, const torch::Tensor& hi, const std::vector<int64_t>& res,
               const std::vector<int64_t>& offsets, const std::vector<bool>& dense, int64_t log2_table) {
  TORCH_CHECK(lo.numel() == 3 && hi.numel() == 3, "bounds must have 3 values");
  TORCH_CHECK(res.size() == offsets.size() && res.size() == dense.size(), "level lists differ in length");
  auto l = lo.to(torch::kFloat32).contiguous(), h = hi.to(torch::kFloat32).contiguous();
  Grid g;
  for (int a = 0; a < 3; ++a) {
    g.lo[a] = l.data_ptr<float>()[a];
    g.ext[a] = std::max(h.data_ptr<float>()[a] - g.lo[a], 1e-6f);
  }
  g.mask = static_cast<uint32_t>((int64_t(1) << log2_table) - 1);
  for (size_t i = 0; i < res.size(); ++i) {
    int64_t r1 = res[i] + 1;
    g.levels.push_back({static_cast<float>(res[i]), r1, r1 * r1, offsets[i], static_cast<bool>(dense[i])});
  }
  return g;
}

// Unit-cube coordinates of one point (clamped onto the box, as HashGrid.normalise).
inline void normalise(const Grid& g, const float* p, float u[3]) {
  for (int a = 0; a < 3; ++a) u[a] = std::min(std::max((p[a] - g.lo[a]) / g.ext[a], 0.0f), 1.0f);
}

// Table rows and trilinear weights of the 8 corners of one point at one level.
inline void corners(const Grid& g, const Level& lv, const float u[3], int64_t row[8], float w[8]) {
  int64_t i0[3];
  float f[3];
  for (int a = 0; a < 3; ++a) {
    float pos = u[a] * lv.res;
    float fl = std::min(std::floor(pos), lv.res - 1.0f);
    i0[a] = static_cast<int64_t>(fl);
    f[a] = pos - fl;
  }
  for (int c = 0; c < 8; ++c) {
    int bx = c & 1, by = (c >> 1) & 1, bz = (c >> 2) & 1;
    int64_t x = i0[0] + bx, y = i0[1] + by, z = i0[2] + bz;
    int64_t r;
    if (lv.dense) {
      r = x + y * lv.stride1 + z * lv.stride2;
    } else {
      // Low 32 bits of the int64 products are all the masked hash needs.
      uint32_t hsh = static_cast<uint32_t>(x) ^ (static_cast<uint32_t>(y) * 2654435761u) ^
                     (static_cast<uint32_t>(z) * 805459861u);
      r = static_cast<int64_t>(hsh & g.mask);
    }
    row[c] = r + lv.offset;
    float wz = bz ? f[2] : 1.0f - f[2], wy = by ? f[1] : 1.0f - f[1], wx = bx ? f[0] : 1.0f - f[0];
    w[c] = (wz * wy) * wx;
  }
}

void check_inputs(const torch::Tensor& xyz, const torch::Tensor& table) {
  TORCH_CHECK(xyz.device().is_cpu() && table.device().is_cpu(), "native hash grid is CPU-only");
  TORCH_CHECK(xyz.scalar_type() == torch::kFloat32 && table.scalar_type() == torch::kFloat32, "float32 only");
  TORCH_CHECK(xyz.dim() == 2 && xyz.size(1) == 3, "xyz must be (N, 3)");
  TORCH_CHECK(table.dim() == 2, "table must be (rows, F)");
}

// Per-point work of the forward and the backward's scatter, with the feature count F fixed at compile time
// for the common widths (the inner loops become a few vector instructions).
template <int64_t FF>
void forward_range(const Grid& g, const float* __restrict__ P, const float* __restrict__ T, float* __restrict__ O,
                   int64_t n_levels, int64_t Fr, int64_t b, int64_t e) {
  const int64_t F = FF > 0 ? FF : Fr;
  int64_t row[8];
  float w[8], u[3];
  for (int64_t i = b; i < e; ++i) {
    normalise(g, P + 3 * i, u);
    for (int64_t l = 0; l < n_levels; ++l) {
      corners(g, g.levels[l], u, row, w);
      float acc[FF > 0 ? FF : 64];
      for (int64_t k = 0; k < F; ++k) acc[k] = 0.0f;
      for (int c = 0; c < 8; ++c) {
        const float* __restrict__ t = T + row[c] * F;
        for (int64_t k = 0; k < F; ++k) acc[k] += w[c] * t[k];
      }
      float* __restrict__ o = O + (i * n_levels + l) * F;
      for (int64_t k = 0; k < F; ++k) o[k] = acc[k];
    }
  }
}

// Prefetch distance (rows) of the lazy-Adam loop: ascending rows, but with gaps the hardware prefetcher
// does not follow.
constexpr int64_t kPrefetchAhead = 8;

// One level's table gradient, summed per touched row: the level's 8n (row, corner) entries are radix-sorted
// by row (stable, 9-bit passes; rows are < 2^18 within a level), then each run of one row is summed in
// entry order (point order, corner order) - a fixed order, so the sums are deterministic. Compared with a
// scatter into a table-sized scratch buffer this touches no memory beyond the batch's own, and yields the
// rows already ascending. `sort_level` fills the work buffers and counts the rows; `sum_level` writes them.
// Dense levels (at most 2^T rows, mostly far fewer) instead accumulate into a level-sized buffer that stays
// in cache (`scatter_dense` / `emit_dense`): the same sums in the same order, without the sort.
struct LevelWork {
  std::vector<uint32_t> key, ent, key2, ent2;
  std::vector<float> ws;
  std::vector<float> acc;      // dense levels: (level rows, F) sums, all zero between calls
  std::vector<uint8_t> flag;   // dense levels: rows touched by this call
  std::vector<int64_t> list;   // dense levels: touched rows (level-local), ascending
  bool dense = false;
  int64_t rows = 0;
};

template <int64_t FF>
void scatter_dense(const Grid& g, const Level& lv, const float* __restrict__ P, const float* __restrict__ G,
                   int64_t n, int64_t n_levels, int64_t l, int64_t Fr, LevelWork& wk) {
  const int64_t F = FF > 0 ? FF : Fr;
  const int64_t size = lv.stride2 * lv.stride1;
  if (static_cast<int64_t>(wk.flag.size()) != size || static_cast<int64_t>(wk.acc.size()) != size * F) {
    wk.acc.assign(static_cast<size_t>(size * F), 0.0f);
    wk.flag.assign(static_cast<size_t>(size), 0);
  }
  float* __restrict__ A = wk.acc.data();
  uint8_t* __restrict__ U = wk.flag.data();
  int64_t row[8];
  float w[8], u[3];
  for (int64_t i = 0; i < n; ++i) {
    normalise(g, P + 3 * i, u);
    corners(g, lv, u, row, w);
    const float* __restrict__ gi = G + (i * n_levels + l) * F;
    for (int c = 0; c < 8; ++c) {
      float* __restrict__ a = A + (row[c] - lv.offset) * F;
      for (int64_t q = 0; q < F; ++q) a[q] += w[c] * gi[q];
    }
    for (int c = 0; c < 8; ++c) U[row[c] - lv.offset] = 1;  // after the float writes: byte stores alias all
  }
  wk.list.clear();
  int64_t r = 0;
  for (; r + 8 <= size; r += 8) {  // 8 flags at a time: most words of a big level are untouched
    uint64_t word;
    std::memcpy(&word, U + r, 8);
    if (word == 0) continue;
    for (int64_t q = r; q < r + 8; ++q)
      if (U[q]) wk.list.push_back(q);
  }
  for (; r < size; ++r)
    if (U[r]) wk.list.push_back(r);
  wk.dense = true;
  wk.rows = static_cast<int64_t>(wk.list.size());
}

void emit_dense(const Level& lv, int64_t F, LevelWork& wk, int64_t* __restrict__ rows_out,
                float* __restrict__ vals_out) {
  float* __restrict__ A = wk.acc.data();
  for (int64_t j = 0; j < wk.rows; ++j) {
    const int64_t r = wk.list[j];
    rows_out[j] = r + lv.offset;
    for (int64_t q = 0; q < F; ++q) {
      vals_out[j * F + q] = A[r * F + q];
      A[r * F + q] = 0.0f;
    }
    wk.flag[r] = 0;
  }
}

void sort_level(const Grid& g, const Level& lv, const float* __restrict__ P, int64_t n, LevelWork& wk) {
  const int64_t m = n * 8;
  wk.dense = false;
  for (auto* v : {&wk.key, &wk.ent, &wk.key2, &wk.ent2}) v->resize(m);  // capacity persists between calls
  wk.ws.resize(m);
  uint32_t* key = wk.key.data();
  uint32_t* ent = wk.ent.data();
  int64_t row[8];
  float u[3];
  uint32_t max_key = 0;
  for (int64_t i = 0; i < n; ++i) {
    normalise(g, P + 3 * i, u);
    corners(g, lv, u, row, wk.ws.data() + i * 8);
    for (int c = 0; c < 8; ++c) {
      const uint32_t k = static_cast<uint32_t>(row[c] - lv.offset);
      key[i * 8 + c] = k;
      ent[i * 8 + c] = static_cast<uint32_t>(i * 8 + c);
      max_key = std::max(max_key, k);
    }
  }
  for (int shift = 0; (max_key >> shift) != 0; shift += 9) {
    int64_t count[513] = {0};
    for (int64_t j = 0; j < m; ++j) ++count[((key[j] >> shift) & 511u) + 1];
    for (int b = 0; b < 512; ++b) count[b + 1] += count[b];
    uint32_t* key2 = wk.key2.data();
    uint32_t* ent2 = wk.ent2.data();
    for (int64_t j = 0; j < m; ++j) {
      const int64_t d = count[(key[j] >> shift) & 511u]++;
      key2[d] = key[j];
      ent2[d] = ent[j];
    }
    wk.key.swap(wk.key2);
    wk.ent.swap(wk.ent2);
    key = wk.key.data();
    ent = wk.ent.data();
  }
  int64_t runs = m > 0 ? 1 : 0;
  for (int64_t j = 1; j < m; ++j) runs += key[j] != key[j - 1];
  wk.rows = runs;
}

template <int64_t FF>
void sum_level(const Level& lv, const float* __restrict__ G, int64_t n, int64_t n_levels, int64_t l, int64_t Fr,
               const LevelWork& wk, int64_t* __restrict__ rows_out, float* __restrict__ vals_out) {
  const int64_t F = FF > 0 ? FF : Fr;
  const int64_t m = n * 8;
  const uint32_t* key = wk.key.data();
  const uint32_t* ent = wk.ent.data();
  const float* ws = wk.ws.data();
  int64_t r = 0;
  for (int64_t j = 0; j < m; ++r) {
    const uint32_t k = key[j];
    float acc[FF > 0 ? FF : 64];
    for (int64_t q = 0; q < F; ++q) acc[q] = 0.0f;
    for (; j < m && key[j] == k; ++j) {
      const uint32_t e = ent[j];
      const float w = ws[e];
      const float* __restrict__ gi = G + ((e >> 3) * n_levels + l) * F;
      for (int64_t q = 0; q < F; ++q) acc[q] += w * gi[q];
    }
    rows_out[r] = static_cast<int64_t>(k) + lv.offset;
    for (int64_t q = 0; q < F; ++q) vals_out[r * F + q] = acc[q];
  }
}

template <typename Fn>
void dispatch_features(int64_t F, Fn&& fn) {
  TORCH_CHECK(F >= 1 && F <= 64, "hash grid: 1..64 features per level supported, got ", F);
  switch (F) {
    case 2: fn(std::integral_constant<int64_t, 2>{}); break;
    case 4: fn(std::integral_constant<int64_t, 4>{}); break;
    case 8: fn(std::integral_constant<int64_t, 8>{}); break;
    default: fn(std::integral_constant<int64_t, 0>{}); break;
  }
}

}  // namespace

// (N, 3) world points -> (N, n_levels * F) features.
torch::Tensor encode_forward(torch::Tensor xyz, torch::Tensor table, torch::Tensor lo, torch::Tensor hi,
                             std::vector<int64_t> res, std::vector<int64_t> offsets, std::vector<bool> dense,
                             int64_t log2_table, int64_t n_levels) {
  check_inputs(xyz, table);
  xyz = xyz.contiguous();
  table = table.contiguous();
  Grid g = make_grid(lo, hi, res, offsets, dense, log2_table);
  const int64_t n = xyz.size(0), F = table.size(1);
  auto out = torch::empty({n, n_levels * F}, xyz.options());
  const float* P = xyz.data_ptr<float>();
  const float* T = table.data_ptr<float>();
  float* O = out.data_ptr<float>();
  dispatch_features(F, [&](auto ff) {
    at::parallel_for(0, n, 1024, [&](int64_t b, int64_t e) {
      forward_range<decltype(ff)::value>(g, P, T, O, n_levels, F, b, e);
    });
  });
  return out;
}

// d(loss)/d(table) of encode_forward as (touched rows ascending, their summed gradients (m, F)).
std::vector<torch::Tensor> encode_backward(torch::Tensor xyz, torch::Tensor grad_out, torch::Tensor lo,
                                           torch::Tensor hi, std::vector<int64_t> res, std::vector<int64_t> offsets,
                                           std::vector<bool> dense, int64_t log2_table, int64_t n_levels,
                                           int64_t features) {
  TORCH_CHECK(xyz.device().is_cpu() && xyz.scalar_type() == torch::kFloat32 && xyz.dim() == 2 && xyz.size(1) == 3,
              "xyz must be CPU float32 (N, 3)");
  TORCH_CHECK(n_levels >= 1 && n_levels <= static_cast<int64_t>(res.size()), "bad level count");
  TORCH_CHECK(xyz.size(0) < (int64_t(1) << 28), "hash grid backward: at most 2^28 points per call");
  xyz = xyz.contiguous();
  grad_out = grad_out.to(torch::kFloat32).contiguous();
  Grid g = make_grid(lo, hi, res, offsets, dense, log2_table);
  const int64_t n = xyz.size(0), F = features;
  TORCH_CHECK(grad_out.size(0) == n && grad_out.size(1) == n_levels * F, "grad_out shape mismatch");
  const float* P = xyz.data_ptr<float>();
  const float* G = grad_out.data_ptr<float>();
  // Work buffers persist between calls (no page faults for fresh memory each step); the lock keeps two
  // concurrent callers from sharing them.
  static std::mutex mu;
  static std::vector<LevelWork> pool;
  std::lock_guard<std::mutex> lock(mu);
  if (static_cast<int64_t>(pool.size()) < n_levels) pool.resize(n_levels);
  // Levels go to threads dynamically, hashed (sorted, the slower ones) first: a static split would give one
  // thread the cheap dense levels and the other the hashed ones.
  std::vector<int64_t> order;
  for (int64_t l = n_levels - 1; l >= 0; --l)
    if (!g.levels[l].dense) order.push_back(l);
  for (int64_t l = n_levels - 1; l >= 0; --l)
    if (g.levels[l].dense) order.push_back(l);
  const int64_t slots = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n_levels));
  auto each_level = [&](auto&& work) {
    std::atomic<int64_t> next{0};
    at::parallel_for(0, slots, 1, [&](int64_t, int64_t) {
      for (int64_t k = next++; k < n_levels; k = next++) work(order[k]);
    });
  };
  dispatch_features(F, [&](auto ff) {
    each_level([&](int64_t l) {
      if (g.levels[l].dense)
        scatter_dense<decltype(ff)::value>(g, g.levels[l], P, G, n, n_levels, l, F, pool[l]);
      else
        sort_level(g, g.levels[l], P, n, pool[l]);
    });
  });
  // Levels own ascending, disjoint row ranges: their results concatenate into one ascending list.
  std::vector<int64_t> start(n_levels + 1, 0);
  for (int64_t l = 0; l < n_levels; ++l) start[l + 1] = start[l] + pool[l].rows;
  auto rows_t = torch::empty({start[n_levels]}, torch::dtype(torch::kInt64));
  auto vals_t = torch::empty({start[n_levels], F}, xyz.options());
  int64_t* R = rows_t.data_ptr<int64_t>();
  float* V = vals_t.data_ptr<float>();
  dispatch_features(F, [&](auto ff) {
    each_level([&](int64_t l) {
      if (pool[l].dense)
        emit_dense(g.levels[l], F, pool[l], R + start[l], V + start[l] * F);
      else
        sum_level<decltype(ff)::value>(g.levels[l], G, n, n_levels, l, F, pool[l], R + start[l], V + start[l] * F);
    });
  });
  return {rows_t, vals_t};
}

// Lazy Adam on the rows `rows` of param/exp_avg/exp_avg_sq with their gradients `grad` (m, F): the update
// of SparseRowAdam's tensor path, fused per row. Rows must be strictly ascending (so each is updated once
// and threads never share one): if they are not, nothing is changed and false is returned.
bool sparse_adam_(torch::Tensor param, torch::Tensor exp_avg, torch::Tensor exp_avg_sq, torch::Tensor rows,
                  torch::Tensor grad, double lr, double beta1, double beta2, double eps, double bias1,
                  double bias2) {
  TORCH_CHECK(param.is_contiguous() && exp_avg.is_contiguous() && exp_avg_sq.is_contiguous(), "contiguous state");
  TORCH_CHECK(param.scalar_type() == torch::kFloat32, "float32 only");
  rows = rows.to(torch::kInt64).contiguous();
  grad = grad.to(torch::kFloat32).contiguous();
  const int64_t m = rows.size(0), F = param.size(1);
  const int64_t* __restrict__ R = rows.data_ptr<int64_t>();
  TORCH_CHECK(grad.size(0) == m && grad.size(1) == F, "grad shape mismatch");
  for (int64_t j = 0; j < m; ++j)
    if (R[j] < 0 || R[j] >= param.size(0) || (j > 0 && R[j] <= R[j - 1])) return false;
  float* __restrict__ Pp = param.data_ptr<float>();
  float* __restrict__ M = exp_avg.data_ptr<float>();
  float* __restrict__ Vv = exp_avg_sq.data_ptr<float>();
  const float* __restrict__ Gr = grad.data_ptr<float>();
  const float b1 = static_cast<float>(beta1), b2 = static_cast<float>(beta2);
  const float c1 = static_cast<float>(1.0 - beta1), c2 = static_cast<float>(1.0 - beta2);
  const float bc1 = static_cast<float>(bias1), bc2 = static_cast<float>(bias2);
  const float fl = static_cast<float>(lr), fe = static_cast<float>(eps);
  at::parallel_for(0, m, 4096, [&](int64_t b, int64_t e) {
    for (int64_t j = b; j < e; ++j) {
      const int64_t base = R[j] * F;
      if (j + kPrefetchAhead < e) {  // ascending rows, but with gaps the hardware prefetcher does not follow
        const int64_t ahead = R[j + kPrefetchAhead] * F;
        __builtin_prefetch(Pp + ahead, 1);
        __builtin_prefetch(M + ahead, 1);
        __builtin_prefetch(Vv + ahead, 1);
      }
      for (int64_t k = 0; k < F; ++k) {
        const float gk = Gr[j * F + k];
        float mk = M[base + k] * b1 + c1 * gk;
        float vk = Vv[base + k] * b2 + c2 * gk * gk;
        M[base + k] = mk;
        Vv[base + k] = vk;
        Pp[base + k] -= fl * ((mk / bc1) / (std::sqrt(vk / bc2) + fe));
      }
    }
  });
  return true;
}

// attention.cpp
std::vector<at::Tensor> attention_forward(at::Tensor t0, at::Tensor nb, at::Tensor pos, at::Tensor he, at::Tensor R,
                                          at::Tensor W);
std::vector<at::Tensor> attention_backward(at::Tensor gU, at::Tensor t0, at::Tensor nb, at::Tensor pos,
                                           at::Tensor he, at::Tensor R, at::Tensor A, at::Tensor W, bool want_dnb);

// losses.cpp
std::vector<at::Tensor> info_nce_forward(at::Tensor cos, at::Tensor inv, double scale, at::Tensor weights,
                                         bool symmetric);

// scores.cpp
at::Tensor half_matvec(at::Tensor coef, at::Tensor queries);
void half_matvec_out(at::Tensor coef, at::Tensor queries, at::Tensor out);
bool half_matvec_vectorised(int64_t k);
void quant_matvec_out(at::Tensor coef, at::Tensor scale, at::Tensor queries, at::Tensor out);
bool quant_matvec_vectorised(int64_t k);
std::string vector_isa();
std::vector<at::Tensor> score_histogram(at::Tensor scores, int64_t bins);

// linear.cpp
int64_t linear_panel_width();
at::Tensor pack_linear_weight(at::Tensor weight);
at::Tensor packed_linear(at::Tensor x, at::Tensor packed, at::Tensor bias, int64_t n);

// segments.cpp
at::Tensor segment_components(at::Tensor xyz, at::Tensor normals, at::Tensor known, at::Tensor colors, int64_t k,
                              double radius, double min_cos, double color_tol);
at::Tensor grid_components(at::Tensor keys);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("info_nce_forward", &info_nce_forward, "grouped InfoNCE with its gradients (CPU)");
  m.def("attention_forward", &attention_forward, "centre-query token attention mixing, forward (CPU)");
  m.def("attention_backward", &attention_backward, "centre-query token attention mixing, backward (CPU)");
  m.def("encode_forward", &encode_forward, "hash-grid encoding, forward (CPU)");
  m.def("encode_backward", &encode_backward, "hash-grid encoding, table gradient (CPU)");
  m.def("sparse_adam_", &sparse_adam_, "fused lazy Adam on unique rows (CPU)");
  m.def("half_matvec", &half_matvec, "float16 coefficients times float32 queries, (n, m) float32 (CPU)");
  m.def("half_matvec_out", &half_matvec_out, "half_matvec written into a contiguous (n, m) float32 out (CPU)");
  m.def("half_matvec_vectorised", &half_matvec_vectorised, "whether half_matvec has a vector path for rows of k coefficients");
  m.def("quant_matvec_out", &quant_matvec_out, "int8 rows with per-row scales times queries, into out (CPU)");
  m.def("quant_matvec_vectorised", &quant_matvec_vectorised, "whether quant_matvec has a vector path for rows of k");
  m.def("vector_isa", &vector_isa, "the vector path this build compiled: avx512, avx2 or portable");
  m.def("score_histogram", &score_histogram, "histogram of the finite scores over their range (CPU)");
  m.def("linear_panel_width", &linear_panel_width, "output columns per panel of pack_linear_weight");
  m.def("pack_linear_weight", &pack_linear_weight, "an (n, k) linear weight as packed_linear's panels (CPU)");
  m.def("packed_linear", &packed_linear, "x W^T + b for a few rows x, W as packed panels (CPU)");
  m.def("grid_components", &grid_components, "components of the 26-connected occupied cells of packed keys (CPU)");
  m.def("segment_components", &segment_components, "components of the kNN segmentation graph (CPU)");
}
