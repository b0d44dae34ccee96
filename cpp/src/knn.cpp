#include "perceptcore/knn.hpp"

#include <nanoflann.hpp>

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <stdexcept>
#include <unordered_map>

#include "perceptcore/parallel.hpp"

// The search is exact but does not visit every point near the query. Each trajectory's points
// are split into small spatial clusters ("chunks", at most kChunk points, by recursive median
// splits); nanoflann's KD-tree indexes the chunks' centres. A chunk with centre c and radius R
// cannot hold a point nearer than (|q - c| - R)^2, so whole chunks are skipped when they belong
// to the excluded trajectory, to a trajectory already found nearer, or lie beyond the k-th
// trajectory. Only the other chunks' points are measured. Along densely sampled trajectories
// this skips most of the points inside the k-th trajectory's radius, which a point-by-point
// search with the same constraint would all have to visit.

namespace perceptcore {
namespace {

#if NANOFLANN_VERSION < 0x150
using SearchParameters = nanoflann::SearchParams;
#else
using SearchParameters = nanoflann::SearchParameters;
#endif

constexpr std::int64_t kChunk = 8;

// nanoflann's dataset adaptor over the chunk centres. DIM > 0 fixes the dimension at compile
// time, so the distance loop unrolls.
template <int DIM>
struct CentreCloud {
  const double* centres;
  std::int64_t count;
  std::int64_t dim;

  std::size_t kdtree_get_point_count() const { return static_cast<std::size_t>(count); }
  double kdtree_get_pt(std::size_t i, std::size_t d) const {
    const std::int64_t stride = DIM > 0 ? DIM : dim;
    return centres[static_cast<std::int64_t>(i) * stride + static_cast<std::int64_t>(d)];
  }
  template <class BBox>
  bool kdtree_get_bbox(BBox&) const {
    return false;
  }
};

// What the search reads of one chunk, in one cache line's quarter.
struct ChunkInfo {
  std::int64_t trajectory;
  double radius;  // rounded up
  std::int64_t begin, end;  // its points
};

}  // namespace

// The chunks, in Morton (Z-) order of their centres so that chunks near in space are near in
// memory, and their points, chunk by chunk.
struct NeighborIndex::Chunks {
  std::int64_t dim = 0;
  std::vector<ChunkInfo> info;
  std::vector<double> centre;                // [chunks, dim]
  std::vector<double> points;                // [N, dim]
  std::vector<std::int64_t> original_index;  // position in the caller's states of each point
  double max_radius = 0;
};

namespace {

// A result set over chunk centres (nanoflann's duck-typed interface: addPoint, worstDist, full)
// that keeps the k nearest trajectories, each with its nearest point measured so far. The
// worst distance it reports, (sqrt(d_k) + max_radius)^2, is the farthest a centre can be and
// still hold a point nearer than the k-th trajectory: the tree prunes exactly.
class DistinctTrajectoryResultSet {
 public:
  DistinctTrajectoryResultSet(const NeighborIndex::Chunks& chunks, const double* query,
                              std::int64_t k, bool has_exclude, std::int64_t excluded,
                              std::int64_t* indices, double* dist2, std::int64_t* slot_trajectory)
      : c_(chunks),
        query_(query),
        k_(k),
        has_exclude_(has_exclude),
        excluded_(excluded),
        indices_(indices),
        dist2_(dist2),
        trajectory_(slot_trajectory) {}

  bool full() const { return count_ == k_; }
  double worstDist() const { return worst_centre_; }

  template <class Index>
  bool addPoint(double centre_dist2, Index chunk_index) {
    // nanoflann tests a leaf against the worst distance as it was on entering the leaf.
    if (centre_dist2 >= worst_centre_) return true;
    const ChunkInfo& chunk = c_.info[static_cast<std::size_t>(chunk_index)];
    const std::int64_t traj = chunk.trajectory;
    if (has_exclude_ && traj == excluded_) return true;
    const double gap = std::sqrt(centre_dist2) - chunk.radius;
    const double bound = gap > 0 ? gap * gap : 0.0;  // no point of the chunk is nearer
    std::int64_t slot = 0;
    while (slot < count_ && trajectory_[slot] != traj) ++slot;
    double best = slot < count_ ? dist2_[slot] : (count_ == k_ ? dist2_[k_ - 1] : kInf);
    if (bound >= best) return true;
    std::int64_t best_point = -1;
    const std::int64_t dim = c_.dim;
    for (std::int64_t p = chunk.begin; p < chunk.end; ++p) {
      const double* x = c_.points.data() + p * dim;
      double d = 0;
      for (std::int64_t j = 0; j < dim; ++j) {
        const double diff = query_[j] - x[j];
        d += diff * diff;
      }
      if (d < best) {
        best = d;
        best_point = p;
      }
    }
    if (best_point >= 0) place(slot, traj, best, best_point);
    return true;
  }

 private:
  static constexpr double kInf = std::numeric_limits<double>::infinity();

  // Puts trajectory traj at distance d: into its own slot (if held), a new one, or the last.
  void place(std::int64_t slot, std::int64_t traj, double d, std::int64_t point) {
    if (slot == count_) slot = count_ < k_ ? count_++ : k_ - 1;
    while (slot > 0 && dist2_[slot - 1] > d) {
      dist2_[slot] = dist2_[slot - 1];
      indices_[slot] = indices_[slot - 1];
      trajectory_[slot] = trajectory_[slot - 1];
      --slot;
    }
    dist2_[slot] = d;
    indices_[slot] = point;
    trajectory_[slot] = traj;
    if (count_ == k_) {
      const double reach = std::sqrt(dist2_[k_ - 1]) + c_.max_radius;
      worst_centre_ = reach * reach;
    }
  }

  const NeighborIndex::Chunks& c_;
  const double* query_;
  std::int64_t k_;
  bool has_exclude_;
  std::int64_t excluded_;
  std::int64_t* indices_;
  double* dist2_;
  std::int64_t* trajectory_;
  std::int64_t count_ = 0;
  double worst_centre_ = kInf;
};

// A Morton (Z-order) permutation of n points [n, dim]: neighbours in space end up near each
// other in the permutation.
std::vector<std::int64_t> morton_order(const std::vector<double>& points, std::int64_t n,
                                       std::int64_t dim) {
  const int bits = static_cast<int>(std::min<std::int64_t>(21, 63 / dim));
  const std::int64_t used = std::min<std::int64_t>(dim, 63);
  std::vector<double> lo(dim, std::numeric_limits<double>::infinity());
  std::vector<double> hi(dim, -std::numeric_limits<double>::infinity());
  for (std::int64_t i = 0; i < n; ++i) {
    for (std::int64_t d = 0; d < dim; ++d) {
      lo[d] = std::min(lo[d], points[i * dim + d]);
      hi[d] = std::max(hi[d], points[i * dim + d]);
    }
  }
  const double cells = static_cast<double>((std::uint64_t{1} << bits) - 1);
  std::vector<std::uint64_t> code(n, 0);
  for (std::int64_t i = 0; i < n; ++i) {
    std::uint64_t key = 0;
    for (std::int64_t d = 0; d < used; ++d) {
      const double span = hi[d] - lo[d];
      const auto q = static_cast<std::uint64_t>(span > 0 ? (points[i * dim + d] - lo[d]) / span * cells : 0.0);
      for (int b = 0; b < bits; ++b) key |= ((q >> b) & 1u) << (b * used + d);
    }
    code[i] = key;
  }
  std::vector<std::int64_t> order(n);
  std::iota(order.begin(), order.end(), std::int64_t{0});
  std::stable_sort(order.begin(), order.end(),
                   [&](std::int64_t a, std::int64_t b) { return code[a] < code[b]; });
  return order;
}

// Splits points[ids[lo:hi]] (one trajectory's) into chunks by recursive median splits along the
// widest axis, until a chunk has at most kChunk points and a bounding-box diagonal of at most
// `cap` (or a single point). Appends each chunk's ids to `out`, its end to `ends` and its
// diagonal to `diagonals`.
void split_chunks(const double* points, std::int64_t dim, std::vector<std::int64_t>& ids,
                  std::size_t lo, std::size_t hi, double cap, std::vector<std::int64_t>& out,
                  std::vector<std::int64_t>& ends, std::vector<double>& diagonals) {
  std::int64_t axis = 0;
  double widest = -1, diagonal2 = 0;
  for (std::int64_t d = 0; d < dim; ++d) {
    double a = std::numeric_limits<double>::infinity(), b = -a;
    for (std::size_t i = lo; i < hi; ++i) {
      a = std::min(a, points[ids[i] * dim + d]);
      b = std::max(b, points[ids[i] * dim + d]);
    }
    diagonal2 += (b - a) * (b - a);
    if (b - a > widest) {
      widest = b - a;
      axis = d;
    }
  }
  const double diagonal = std::sqrt(diagonal2);
  if (hi - lo == 1 || (hi - lo <= static_cast<std::size_t>(kChunk) && diagonal <= cap)) {
    out.insert(out.end(), ids.begin() + lo, ids.begin() + hi);
    ends.push_back(static_cast<std::int64_t>(out.size()));
    diagonals.push_back(diagonal);
    return;
  }
  const std::size_t mid = lo + (hi - lo) / 2;
  std::nth_element(ids.begin() + lo, ids.begin() + mid, ids.begin() + hi,
                   [&](std::int64_t a, std::int64_t b) {
                     return points[a * dim + axis] < points[b * dim + axis];
                   });
  split_chunks(points, dim, ids, lo, mid, cap, out, ends, diagonals);
  split_chunks(points, dim, ids, mid, hi, cap, out, ends, diagonals);
}

}  // namespace

struct NeighborIndex::Tree {
  virtual ~Tree() = default;
  virtual void find(DistinctTrajectoryResultSet& result, const double* query) const = 0;
};

namespace {

template <int DIM>
struct KDTree final : NeighborIndex::Tree {
  using Metric = nanoflann::L2_Simple_Adaptor<double, CentreCloud<DIM>, double, std::size_t>;
  using Index = nanoflann::KDTreeSingleIndexAdaptor<Metric, CentreCloud<DIM>, DIM, std::size_t>;

  CentreCloud<DIM> cloud;
  Index index;

  KDTree(const double* centres, std::int64_t count, std::int64_t dim)
      : cloud{centres, count, dim},
        index(static_cast<std::size_t>(dim), cloud, nanoflann::KDTreeSingleIndexAdaptorParams(8)) {}

  void find(DistinctTrajectoryResultSet& result, const double* query) const override {
    index.findNeighbors(result, query, SearchParameters());
  }
};

std::unique_ptr<NeighborIndex::Tree> make_tree(const double* centres, std::int64_t n, std::int64_t dim) {
  switch (dim) {
    case 1: return std::make_unique<KDTree<1>>(centres, n, dim);
    case 2: return std::make_unique<KDTree<2>>(centres, n, dim);
    case 3: return std::make_unique<KDTree<3>>(centres, n, dim);
    case 4: return std::make_unique<KDTree<4>>(centres, n, dim);
    case 5: return std::make_unique<KDTree<5>>(centres, n, dim);
    case 6: return std::make_unique<KDTree<6>>(centres, n, dim);
    case 7: return std::make_unique<KDTree<7>>(centres, n, dim);
    case 8: return std::make_unique<KDTree<8>>(centres, n, dim);
    default: return std::make_unique<KDTree<-1>>(centres, n, dim);
  }
}

}  // namespace

NeighborIndex::NeighborIndex(const double* states, const std::int64_t* trajectory,
                             std::int64_t num_points, std::int64_t dim)
    : num_points_(num_points), dim_(dim), chunks_(std::make_unique<Chunks>()) {
  if (num_points < 1) throw std::invalid_argument("NeighborIndex needs at least one point");
  if (dim < 1) throw std::invalid_argument("NeighborIndex needs dim >= 1");
  // Group the points by trajectory (in order of first appearance), then chunk each group.
  std::unordered_map<std::int64_t, std::vector<std::int64_t>> members;
  std::vector<std::int64_t> trajectories;
  for (std::int64_t i = 0; i < num_points; ++i) {
    auto& m = members[trajectory[i]];
    if (m.empty()) trajectories.push_back(trajectory[i]);
    m.push_back(i);
  }
  num_trajectories_ = static_cast<std::int64_t>(trajectories.size());
  // The tree prunes with the largest chunk radius, so a few wide chunks (sparse stretches of a
  // trajectory) would cost every query: a first pass measures typical chunks, the second splits
  // chunks wider than twice the median further.
  std::vector<std::int64_t> order, ends, chunk_trajectory;
  std::vector<double> diagonals;
  auto chunk_all = [&](double cap) {
    order.clear();
    ends.clear();
    chunk_trajectory.clear();
    diagonals.clear();
    for (std::int64_t t : trajectories) {
      auto& ids = members[t];
      const std::size_t before = ends.size();
      split_chunks(states, dim, ids, 0, ids.size(), cap, order, ends, diagonals);
      chunk_trajectory.insert(chunk_trajectory.end(), ends.size() - before, t);
    }
  };
  chunk_all(std::numeric_limits<double>::infinity());
  std::nth_element(diagonals.begin(), diagonals.begin() + diagonals.size() / 2, diagonals.end());
  chunk_all(2 * diagonals[diagonals.size() / 2]);

  const auto num_chunks = static_cast<std::int64_t>(ends.size());
  std::vector<double> centre(num_chunks * dim, 0.0);
  for (std::int64_t k = 0, p = 0; k < num_chunks; ++k) {
    const double size = static_cast<double>(ends[k] - p);
    for (; p < ends[k]; ++p) {
      for (std::int64_t d = 0; d < dim; ++d) centre[k * dim + d] += states[order[p] * dim + d] / size;
    }
  }
  // Lay the chunks out in Morton order of their centres, measuring each one's radius.
  Chunks& c = *chunks_;
  c.dim = dim;
  c.info.resize(num_chunks);
  c.centre.resize(num_chunks * dim);
  c.points.resize(num_points * dim);
  c.original_index.resize(num_points);
  const std::vector<std::int64_t> chunk_order = morton_order(centre, num_chunks, dim);
  std::int64_t written = 0;
  for (std::int64_t k = 0; k < num_chunks; ++k) {
    const std::int64_t from = chunk_order[k];
    const std::int64_t first = from == 0 ? 0 : ends[from - 1];
    const double* cen = centre.data() + from * dim;
    std::copy(cen, cen + dim, c.centre.begin() + k * dim);
    double r2 = 0;
    const std::int64_t begin = written;
    for (std::int64_t p = first; p < ends[from]; ++p, ++written) {
      const double* x = states + order[p] * dim;
      std::copy(x, x + dim, c.points.begin() + written * dim);
      c.original_index[written] = order[p];
      double d2 = 0;
      for (std::int64_t d = 0; d < dim; ++d) d2 += (x[d] - cen[d]) * (x[d] - cen[d]);
      r2 = std::max(r2, d2);
    }
    // Rounded up so that the bound |q - c| - R never exceeds a true distance.
    const double radius = std::sqrt(r2) * (1 + 1e-12) + 1e-300;
    c.info[k] = ChunkInfo{chunk_trajectory[from], radius, begin, written};
    c.max_radius = std::max(c.max_radius, radius);
  }
  tree_ = make_tree(c.centre.data(), num_chunks, dim);
}

NeighborIndex::~NeighborIndex() = default;

void NeighborIndex::knn_distinct(const double* queries, std::int64_t num_queries, std::int64_t k,
                                 const std::int64_t* exclude, std::int64_t* indices,
                                 double* dist2, int num_threads) const {
  if (k < 1) throw std::invalid_argument("k must be >= 1");
  parallel_for(num_queries, num_threads, 16, [&](std::int64_t begin, std::int64_t end) {
    std::vector<std::int64_t> slot_trajectory(static_cast<std::size_t>(k));
    for (std::int64_t q = begin; q < end; ++q) {
      std::int64_t* row_indices = indices + q * k;
      double* row_dist2 = dist2 + q * k;
      std::fill(row_indices, row_indices + k, std::int64_t{-1});
      std::fill(row_dist2, row_dist2 + k, std::numeric_limits<double>::infinity());
      DistinctTrajectoryResultSet result(*chunks_, queries + q * dim_, k, exclude != nullptr,
                                         exclude != nullptr ? exclude[q] : 0, row_indices,
                                         row_dist2, slot_trajectory.data());
      tree_->find(result, queries + q * dim_);
      for (std::int64_t j = 0; j < k && row_indices[j] >= 0; ++j) {
        row_indices[j] = chunks_->original_index[row_indices[j]];
      }
    }
  });
}

}  // namespace perceptcore
