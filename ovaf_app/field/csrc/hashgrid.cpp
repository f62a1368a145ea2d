// CPU kernels of the multiresolution hash encoding (ovaf_app/field/native.py builds them; this file also
// holds the module's bindings, for attention.cpp's kernels too).
//
// The same maths as HashGrid.corners/forward in hashgrid.py (which stays the reference and the CUDA path):
// per level a corner lattice of resolution R, dense rows x + y(R+1) + z(R+1)^2 where they fit, else the
// hash (x*1 ^ y*2654435761 ^ z*805459861) & (2^T - 1); corner c = 4bz + 2by + bx; weights (wz*wy)*wx.
// Fusing corner maths, gather and weighted sum per point avoids the (N, L, 8, F) temporaries of the
// tensor version, and the backward scatters straight into a persistent scratch table: levels own disjoint
// row ranges, so threads split by level and never race (deterministic, no atomics).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstring>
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

template <int64_t FF>
void scatter_level(const Grid& g, const Level& lv, const float* __restrict__ P, const float* __restrict__ G,
                   float* __restrict__ S, uint8_t* __restrict__ U, const int64_t* __restrict__ order, int64_t n,
                   int64_t n_levels, int64_t l, int64_t Fr) {
  const int64_t F = FF > 0 ? FF : Fr;
  int64_t row[8];
  float w[8], u[3];
  for (int64_t o = 0; o < n; ++o) {
    const int64_t i = order[o];
    normalise(g, P + 3 * i, u);
    corners(g, lv, u, row, w);
    float gi[FF > 0 ? FF : 64];
    for (int64_t k = 0; k < F; ++k) gi[k] = G[(i * n_levels + l) * F + k];
    for (int c = 0; c < 8; ++c) {
      float* __restrict__ s = S + row[c] * F;
      for (int64_t k = 0; k < F; ++k) s[k] += w[c] * gi[k];
    }
    for (int c = 0; c < 8; ++c) U[row[c]] = 1;  // after the float writes: byte stores alias everything
  }
}

// Spread the low 10 bits of v to every third bit (Morton interleave helper).
inline uint64_t spread3(uint64_t v) {
  v &= 0x3ff;
  v = (v | (v << 16)) & 0x30000ff;
  v = (v | (v << 8)) & 0x300f00f;
  v = (v | (v << 4)) & 0x30c30c3;
  v = (v | (v << 2)) & 0x9249249;
  return v;
}

// Point indices in Morton order of their cell on a 1024^3 grid: neighbours in space become neighbours in
// the scatter loop, so they hit the same corner rows while those are still in cache (~30 % faster scatter).
std::vector<int64_t> spatial_order(const Grid& g, const float* P, int64_t n) {
  std::vector<std::pair<uint64_t, int64_t>> keyed(n);
  float u[3];
  for (int64_t i = 0; i < n; ++i) {
    normalise(g, P + 3 * i, u);
    uint64_t c[3];
    for (int a = 0; a < 3; ++a) c[a] = static_cast<uint64_t>(std::min(u[a] * 1024.0f, 1023.0f));
    keyed[i] = {spread3(c[0]) | (spread3(c[1]) << 1) | (spread3(c[2]) << 2), i};
  }
  std::sort(keyed.begin(), keyed.end());
  std::vector<int64_t> order(n);
  for (int64_t i = 0; i < n; ++i) order[i] = keyed[i].second;
  return order;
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

// d(loss)/d(table) of encode_forward, accumulated into `scratch` (rows, F) with `touched` (rows,) uint8
// marking the rows written; then the touched rows (ascending) and their summed gradients are returned and
// both buffers are reset to zero (they stay allocated between steps).
std::vector<torch::Tensor> encode_backward(torch::Tensor xyz, torch::Tensor grad_out, torch::Tensor scratch,
                                           torch::Tensor touched, torch::Tensor lo, torch::Tensor hi,
                                           std::vector<int64_t> res, std::vector<int64_t> offsets,
                                           std::vector<bool> dense, int64_t log2_table, int64_t n_levels) {
  check_inputs(xyz, scratch);
  TORCH_CHECK(scratch.is_contiguous() && touched.is_contiguous() && touched.scalar_type() == torch::kUInt8,
              "scratch buffers must be contiguous (touched: uint8)");
  xyz = xyz.contiguous();
  grad_out = grad_out.to(torch::kFloat32).contiguous();
  Grid g = make_grid(lo, hi, res, offsets, dense, log2_table);
  const int64_t n = xyz.size(0), F = scratch.size(1);
  TORCH_CHECK(grad_out.size(0) == n && grad_out.size(1) == n_levels * F, "grad_out shape mismatch");
  const float* P = xyz.data_ptr<float>();
  const float* G = grad_out.data_ptr<float>();
  float* S = scratch.data_ptr<float>();
  uint8_t* U = touched.data_ptr<uint8_t>();
  // Thread slot s takes levels s, s + T, ...: interleaving mixes cheap dense and cache-missing hashed levels.
  const int64_t slots = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n_levels));
  const std::vector<int64_t> order = spatial_order(g, P, n);  // summation order: fixed by the points alone
  dispatch_features(F, [&](auto ff) {
    at::parallel_for(0, slots, 1, [&](int64_t sb, int64_t se) {
      for (int64_t s = sb; s < se; ++s)
        for (int64_t l = s; l < n_levels; l += slots)
          scatter_level<decltype(ff)::value>(g, g.levels[l], P, G, S, U, order.data(), n, n_levels, l, F);
    });
  });
  // Collect: serial scan of the flags (one byte per row), then a parallel gather-and-clear.
  const int64_t rows_total = scratch.size(0);
  std::vector<int64_t> rows;
  rows.reserve(static_cast<size_t>(std::min<int64_t>(rows_total, n * n_levels * 8)));
  int64_t r = 0;
  for (; r + 8 <= rows_total; r += 8) {
    uint64_t word;
    std::memcpy(&word, U + r, 8);
    if (word == 0) continue;
    for (int64_t q = r; q < r + 8; ++q)
      if (U[q]) rows.push_back(q);
  }
  for (; r < rows_total; ++r)
    if (U[r]) rows.push_back(r);
  const int64_t m = static_cast<int64_t>(rows.size());
  auto rows_t = torch::empty({m}, torch::dtype(torch::kInt64));
  auto vals = torch::empty({m, F}, scratch.options());
  int64_t* R = rows_t.data_ptr<int64_t>();
  float* V = vals.data_ptr<float>();
  at::parallel_for(0, m, 4096, [&](int64_t b, int64_t e) {
    for (int64_t j = b; j < e; ++j) {
      int64_t r = rows[j];
      R[j] = r;
      for (int64_t k = 0; k < F; ++k) {
        V[j * F + k] = S[r * F + k];
        S[r * F + k] = 0.0f;
      }
      U[r] = 0;
    }
  });
  return {rows_t, vals};
}

// Lazy Adam on the rows `rows` (unique) of param/exp_avg/exp_avg_sq with their gradients `grad` (m, F):
// the update of SparseRowAdam's tensor path, fused per row.
void sparse_adam_(torch::Tensor param, torch::Tensor exp_avg, torch::Tensor exp_avg_sq, torch::Tensor rows,
                  torch::Tensor grad, double lr, double beta1, double beta2, double eps, double bias1,
                  double bias2) {
  TORCH_CHECK(param.is_contiguous() && exp_avg.is_contiguous() && exp_avg_sq.is_contiguous(), "contiguous state");
  TORCH_CHECK(param.scalar_type() == torch::kFloat32, "float32 only");
  rows = rows.to(torch::kInt64).contiguous();
  grad = grad.to(torch::kFloat32).contiguous();
  const int64_t m = rows.size(0), F = param.size(1);
  float* __restrict__ Pp = param.data_ptr<float>();
  float* __restrict__ M = exp_avg.data_ptr<float>();
  float* __restrict__ Vv = exp_avg_sq.data_ptr<float>();
  const int64_t* __restrict__ R = rows.data_ptr<int64_t>();
  const float* __restrict__ Gr = grad.data_ptr<float>();
  const float b1 = static_cast<float>(beta1), b2 = static_cast<float>(beta2);
  const float c1 = static_cast<float>(1.0 - beta1), c2 = static_cast<float>(1.0 - beta2);
  const float bc1 = static_cast<float>(bias1), bc2 = static_cast<float>(bias2);
  const float fl = static_cast<float>(lr), fe = static_cast<float>(eps);
  at::parallel_for(0, m, 4096, [&](int64_t b, int64_t e) {
    for (int64_t j = b; j < e; ++j) {
      const int64_t base = R[j] * F;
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
}

// attention.cpp
std::vector<at::Tensor> attention_forward(at::Tensor t0, at::Tensor nb, at::Tensor pos, at::Tensor he, at::Tensor R);
std::vector<at::Tensor> attention_backward(at::Tensor gU, at::Tensor t0, at::Tensor nb, at::Tensor pos,
                                           at::Tensor he, at::Tensor R, at::Tensor A);

// losses.cpp
std::vector<at::Tensor> info_nce_forward(at::Tensor cos, at::Tensor inv, double scale, at::Tensor weights,
                                         bool symmetric);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("info_nce_forward", &info_nce_forward, "grouped InfoNCE with its gradients (CPU)");
  m.def("attention_forward", &attention_forward, "centre-query token attention mixing, forward (CPU)");
  m.def("attention_backward", &attention_backward, "centre-query token attention mixing, backward (CPU)");
  m.def("encode_forward", &encode_forward, "hash-grid encoding, forward (CPU)");
  m.def("encode_backward", &encode_backward, "hash-grid encoding, table gradient (CPU)");
  m.def("sparse_adam_", &sparse_adam_, "fused lazy Adam on unique rows (CPU)");
}
