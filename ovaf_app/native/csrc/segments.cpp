// Connected components of a scene's segmentation graph (ovaf_app/scene/segments.py: the cKDTree + scipy path
// of compute_segments is the reference, and the tests compare the two; they differ only in which of several
// neighbours tied for the k-th place is kept: here the lowest index).
//
// Each point links to its k nearest other points closer than `radius`; a link is cut where the unoriented
// normals differ (|n_i . n_j| < min_cos, unless either normal is unknown) or the colours do (RGB distance >
// color_tol). The neighbour search bins points into cubes of side `radius`, so a point's neighbours lie in the
// 3x3x3 block of cubes around its own. Cubes are sorted by a key in which the three cubes of one (x, y) column
// are consecutive, so a block is nine contiguous runs of the sorted points, found by binary search once per cube.
// The search and the link tests run in parallel; the union-find over the kept links is serial (it is cheap).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <numeric>
#include <utility>
#include <vector>

namespace {

int64_t find_root(std::vector<int64_t>& parent, int64_t i) {
  while (parent[i] != i) {
    parent[i] = parent[parent[i]];  // path halving
    i = parent[i];
  }
  return i;
}

}  // namespace

at::Tensor segment_components(at::Tensor xyz, at::Tensor normals, at::Tensor known, at::Tensor colors, int64_t k,
                              double radius, double min_cos, double color_tol) {
  TORCH_CHECK(xyz.device().is_cpu() && xyz.scalar_type() == at::kDouble && xyz.dim() == 2 && xyz.size(1) == 3 &&
                  xyz.is_contiguous(), "segment_components: xyz must be a contiguous CPU float64 (n, 3) tensor");
  const int64_t n = xyz.size(0);
  for (const at::Tensor* t : {&normals, &colors})
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == at::kFloat && t->dim() == 2 && t->size(0) == n &&
                    t->size(1) == 3 && t->is_contiguous(),
                "segment_components: normals and colors must be contiguous CPU float32 (n, 3) tensors");
  TORCH_CHECK(known.device().is_cpu() && known.scalar_type() == at::kBool && known.dim() == 1 &&
                  known.size(0) == n && known.is_contiguous(), "segment_components: known must be a bool (n,) tensor");
  TORCH_CHECK(k >= 1 && k <= 64, "segment_components: k must be in 1..64");
  TORCH_CHECK(radius > 0 && std::isfinite(radius), "segment_components: radius must be positive");
  at::Tensor labels = at::empty({n}, at::kLong);
  if (n == 0) return labels;
  const double* p = xyz.data_ptr<double>();
  const float* nrm = normals.data_ptr<float>();
  const float* col = colors.data_ptr<float>();
  const bool* kn = known.data_ptr<bool>();

  // Cube coordinates, offset by one so the block around any cube has non-negative coordinates.
  double lo[3] = {p[0], p[1], p[2]}, hi[3] = {p[0], p[1], p[2]};
  for (int64_t i = 0; i < n; ++i)
    for (int d = 0; d < 3; ++d) {
      TORCH_CHECK(std::isfinite(p[3 * i + d]), "segment_components: coordinates must be finite");
      lo[d] = std::min(lo[d], p[3 * i + d]);
      hi[d] = std::max(hi[d], p[3 * i + d]);
    }
  int64_t dim[3];
  double cells = 1.0;
  for (int d = 0; d < 3; ++d) {
    const double span = std::floor((hi[d] - lo[d]) / radius) + 3.0;
    cells *= span;
    dim[d] = static_cast<int64_t>(span);
  }
  TORCH_CHECK(cells < 4.0e18, "segment_components: the cloud spans too many cubes for 64-bit keys");
  std::vector<std::pair<int64_t, int64_t>> keyed(n);  // (cube key, point), sorted: points grouped by cube
  at::parallel_for(0, n, 1 << 14, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) {
      int64_t c[3];
      for (int d = 0; d < 3; ++d) c[d] = static_cast<int64_t>(std::floor((p[3 * i + d] - lo[d]) / radius)) + 1;
      keyed[i] = {(c[0] * dim[1] + c[1]) * dim[2] + c[2], i};
    }
  });
  std::sort(keyed.begin(), keyed.end());
  std::vector<int64_t> key(n), order(n);
  for (int64_t s = 0; s < n; ++s) {
    key[s] = keyed[s].first;
    order[s] = keyed[s].second;
  }
  keyed.clear();
  keyed.shrink_to_fit();

  // Each point's kept links: up to k neighbours (the nearest first), -1 where there are fewer.
  std::vector<int64_t> link(static_cast<size_t>(n) * k, -1);
  const double r2 = radius * radius;
  const float tol = static_cast<float>(color_tol);  // the reference compares float32 distances to a float32 tol
  at::parallel_for(0, n, 1 << 12, [&](int64_t b, int64_t e) {
    std::vector<std::pair<double, int64_t>> best;  // (squared distance, point), ascending
    best.reserve(k + 1);
    int64_t runs[9][2];
    int64_t run_key = -1;
    for (int64_t s = b; s < e; ++s) {
      if (key[s] != run_key) {  // a new cube: find the nine runs of its block
        run_key = key[s];
        const int64_t cz = run_key % dim[2], cxy = run_key / dim[2];
        const int64_t cy = cxy % dim[1], cx = cxy / dim[1];
        int r = 0;
        for (int64_t dx = -1; dx <= 1; ++dx)
          for (int64_t dy = -1; dy <= 1; ++dy, ++r) {
            const int64_t base = ((cx + dx) * dim[1] + (cy + dy)) * dim[2] + cz;
            runs[r][0] = std::lower_bound(key.begin(), key.end(), base - 1) - key.begin();
            runs[r][1] = std::upper_bound(key.begin(), key.end(), base + 1) - key.begin();
          }
      }
      const int64_t i = order[s];
      const double x = p[3 * i], y = p[3 * i + 1], z = p[3 * i + 2];
      best.clear();
      for (int r = 0; r < 9; ++r)
        for (int64_t t = runs[r][0]; t < runs[r][1]; ++t) {
          const int64_t j = order[t];
          if (j == i) continue;
          const double ddx = p[3 * j] - x, ddy = p[3 * j + 1] - y, ddz = p[3 * j + 2] - z;
          const double d2 = ddx * ddx + ddy * ddy + ddz * ddz;
          if (!(d2 < r2)) continue;
          const std::pair<double, int64_t> cand{d2, j};
          if (static_cast<int64_t>(best.size()) == k && !(cand < best.back())) continue;
          best.insert(std::upper_bound(best.begin(), best.end(), cand), cand);
          if (static_cast<int64_t>(best.size()) > k) best.pop_back();
        }
      int64_t* out = link.data() + i * k;
      const float* ni = nrm + 3 * i;
      const float* ci = col + 3 * i;
      for (const auto& nb : best) {
        const int64_t j = nb.second;
        const float* nj = nrm + 3 * j;
        const float* cj = col + 3 * j;
        const float cosine = std::fabs(ni[0] * nj[0] + ni[1] * nj[1] + ni[2] * nj[2]);
        if (!(static_cast<double>(cosine) >= min_cos || !kn[i] || !kn[j])) continue;
        const float dr = cj[0] - ci[0], dg = cj[1] - ci[1], db = cj[2] - ci[2];
        if (!(std::sqrt(dr * dr + dg * dg + db * db) <= tol)) continue;
        *out++ = j;
      }
    }
  });

  // Union-find over the kept links; the smaller root index wins, so the result does not depend on link order.
  std::vector<int64_t> parent(n);
  std::iota(parent.begin(), parent.end(), int64_t{0});
  for (int64_t i = 0; i < n; ++i)
    for (int64_t t = 0; t < k; ++t) {
      const int64_t j = link[i * k + t];
      if (j < 0) break;
      int64_t a = find_root(parent, i), c = find_root(parent, j);
      if (a == c) continue;
      if (a > c) std::swap(a, c);
      parent[c] = a;
    }
  // Labels 0..C-1 in order of each component's first point (the numbering scipy's connected_components gives).
  int64_t* lab = labels.data_ptr<int64_t>();
  std::vector<int64_t> label_of_root(n, -1);
  int64_t next = 0;
  for (int64_t i = 0; i < n; ++i) {
    const int64_t root = find_root(parent, i);
    if (label_of_root[root] < 0) label_of_root[root] = next++;
    lab[i] = label_of_root[root];
  }
  return labels;
}

// Components of the cell graph of a query's selected points (ovaf_app/query/regions.py cluster_labels is the
// reference and the tests compare the two label for label): each point falls in the cell floor(xyz / radius);
// two occupied cells are linked when they are the same or 26-neighbours. Cells are numbered in the order of their
// packed keys (21 bits per axis, biased, as regions._pack), and a component's label is its order of first
// appearance in that numbering, as scipy's connected_components numbers them. keys: (m,) int64 packed cell keys
// (the caller packs and checks the coordinates fit); returns (m,) int64 labels.
at::Tensor grid_components(at::Tensor keys) {
  TORCH_CHECK(keys.device().is_cpu() && keys.scalar_type() == at::kLong && keys.dim() == 1 && keys.is_contiguous(),
              "grid_components: keys must be a contiguous CPU int64 vector");
  const int64_t m = keys.size(0);
  const int64_t* key = keys.data_ptr<int64_t>();
  at::Tensor out = at::empty({m}, at::kLong);
  int64_t* lab = out.data_ptr<int64_t>();
  if (m == 0) return out;
  std::vector<std::pair<int64_t, int64_t>> order(m);  // (key, point), sorted
  for (int64_t i = 0; i < m; ++i) order[i] = {key[i], i};
  std::sort(order.begin(), order.end());
  std::vector<int64_t> cells;          // distinct keys, ascending
  std::vector<int64_t> cell_of(m);     // each point's cell
  for (int64_t i = 0; i < m; ++i) {
    if (cells.empty() || cells.back() != order[i].first) cells.push_back(order[i].first);
    cell_of[order[i].second] = static_cast<int64_t>(cells.size()) - 1;
  }
  const int64_t c = static_cast<int64_t>(cells.size());
  constexpr int kShift = 21;
  std::vector<int64_t> parent(c);
  std::iota(parent.begin(), parent.end(), 0);
  for (int dx = -1; dx <= 1; ++dx)
    for (int dy = -1; dy <= 1; ++dy)
      for (int dz = -1; dz <= 1; ++dz) {
        if (!(dx > 0 || (dx == 0 && (dy > 0 || (dy == 0 && dz > 0))))) continue;  // the 13 half-neighbours
        const int64_t delta = (static_cast<int64_t>(dx) << (2 * kShift)) + (static_cast<int64_t>(dy) << kShift) + dz;
        // The packing is linear, so cells[i] + delta rises with i: one merge-like pass finds every neighbour.
        for (int64_t i = 0, j = 0; i < c; ++i) {
          const int64_t want = cells[i] + delta;
          while (j < c && cells[j] < want) ++j;
          if (j == c) break;
          if (cells[j] != want) continue;
          const int64_t a = find_root(parent, i), b = find_root(parent, j);
          if (a != b) parent[std::max(a, b)] = std::min(a, b);
        }
      }
  std::vector<int64_t> cell_label(c, -1), root_label(c, -1);
  int64_t next = 0;
  for (int64_t i = 0; i < c; ++i) {
    const int64_t r = find_root(parent, i);
    if (root_label[r] < 0) root_label[r] = next++;
    cell_label[i] = root_label[r];
  }
  for (int64_t i = 0; i < m; ++i) lab[i] = cell_label[cell_of[i]];
  return out;
}
