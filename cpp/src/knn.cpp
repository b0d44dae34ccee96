#include "perceptcore/knn.hpp"

#include <Eigen/Dense>
#include <nanoflann.hpp>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <functional>
#include <cstring>
#include <limits>
#include <numeric>
#include <stdexcept>
#include <unordered_map>

#include "perceptcore/parallel.hpp"
#include "target_clones.hpp"

// The search is exact but does not visit every point near the query. Each trajectory's points
// are split into short, thin pieces ("chunks", at most kChunk points lying close to their
// principal line, by recursive median splits), and nanoflann builds a KD-tree over the chunks'
// centres. The search walks that tree with each node's box grown to hold its chunks' points, so
// that a box's distance bounds every point below it. A chunk is skipped when its box or its
// capsule (the segment its points span along their line, widened by their farthest distance
// from it) lies beyond the k-th trajectory or beyond its own trajectory's best point so far, or
// when it belongs to the excluded trajectory. Inside a chunk the points are sorted along the
// line, so a scan outwards from the query's position stops as soon as the distance along the
// line and to it rule out the rest. Along densely sampled trajectories this measures a few
// points per trajectory near the query, where a point-by-point search with the same constraint
// visits every point inside the k-th trajectory's radius.
//
// In many dimensions the tree fails: its depth splits fewer axes than there are, and a box that
// spans most of the others bounds nothing, so the search reads the boxes of most leaves. There
// each trajectory, compact where the set of all of them is not, bounds better: the second
// search keeps a heap of blocks of nearby trajectories (the leaves of a KD-tree that nanoflann
// builds over their centres) and of trajectories, each under its bound (the larger of its box's
// and of its ball's distance), computed four at a time. It takes the nearest: a block puts its
// trajectories in the heap, a trajectory has its chunks read, until the nearest bound lies
// beyond the k-th trajectory. The index picks one search when it is built, by the coordinates
// each reads to answer some of its own points.

// Everything the search calls is inlined into search_all, so that all of it is compiled for the
// vector units that search_all's clone was picked for.
#define PERCEPTCORE_INLINE [[gnu::always_inline]] inline

namespace perceptcore {
namespace {

#if NANOFLANN_VERSION < 0x150
template <class Tree>
const auto& leaf_order(const Tree& t) { return t.vAcc; }
template <class Tree>
const auto* root_of(const Tree& t) { return t.root_node; }
#else
template <class Tree>
const auto& leaf_order(const Tree& t) { return t.vAcc_; }
template <class Tree>
const auto* root_of(const Tree& t) { return t.root_node_; }
#endif

constexpr std::size_t kChunk = 32;       // points a chunk holds at most
constexpr std::int64_t kCalibrationQueries = 256;  // queries that weigh the two searches
constexpr std::int64_t kCalibrationK = 5;          // and their k
constexpr std::size_t kBlockTrajectories = 16;      // trajectories a block holds at most (by trajectories)
constexpr std::size_t kLeafChunks = 64;  // chunks a tree leaf holds at most (a multiple of kBoxPad)
constexpr std::int64_t kBoxPad = 4;      // chunks the leaf's vector loop reads at once
static_assert(kLeafChunks % kBoxPad == 0, "a leaf's rounded-up chunk count must fit its bounds");

// nanoflann's dataset adaptor over the chunk centres.
struct CentreCloud {
  const double* centres;
  std::int64_t count;
  std::int64_t dim;

  std::size_t kdtree_get_point_count() const { return static_cast<std::size_t>(count); }
  double kdtree_get_pt(std::size_t i, std::size_t d) const {
    return centres[static_cast<std::int64_t>(i) * dim + static_cast<std::int64_t>(d)];
  }
  template <class BBox>
  bool kdtree_get_bbox(BBox&) const {
    return false;
  }
};

using CentreTree = nanoflann::KDTreeSingleIndexAdaptor<
    nanoflann::L2_Simple_Adaptor<double, CentreCloud, double, std::size_t>, CentreCloud, -1, std::size_t>;

// What the search reads of a chunk once its box is near enough. The line runs through `centre`
// along the unit `direction`; the points span [t_low, t_high] along it and lie within rho of it.
struct ChunkInfo {
  std::int32_t trajectory;   // dense id, 0 .. trajectories - 1
  std::int32_t size;         // points
  std::int64_t begin;        // first point
  double t_low, t_high, rho;
};

// A tree node: two children, or (child1 < 0) a leaf over chunks [first, last).
struct Node {
  std::int32_t child1, child2, first, last;
};

}  // namespace

struct NeighborIndex::Layout {
  std::int64_t dim = 0;
  std::vector<ChunkInfo> info;               // chunks in the order of the tree's leaves
  std::vector<double> line;                  // [chunks, 2, dim]: centre, direction
  std::vector<double> low, high;             // [dim, chunks]: the chunks' boxes, dimension-major,
                                             // and kBoxPad empty boxes past the end
  std::vector<double> points;                // [N, 1 + dim]: position along the line, then x
  std::vector<std::int64_t> original_index;  // the caller's index of each point
  std::vector<Node> nodes;                   // nodes[0] is the root
  std::vector<double> node_box;              // [nodes, 2, dim]: low corner, high corner
  // The search by trajectories: each trajectory's chunks by_trajectory[first_chunk[t]:
  // first_chunk[t + 1]] and their boxes dimension-major in that order (and kBoxPad empty ones
  // past the end). The trajectories in blocks of nearby ones (the leaves of a KD-tree over their
  // centres): trajectory_at[p], block b the positions block_first[b] to block_first[b + 1].
  // Bounds tables [3 dim + 1, count + kBoxPad], a row per coordinate: the box's low and high
  // corners, the ball's centre and radius, of each trajectory (by position) and of each block.
  bool by_trajectories = false;
  std::vector<std::int32_t> by_trajectory;
  std::vector<std::int64_t> first_chunk;
  std::vector<double> trajectory_low, trajectory_high;
  std::vector<std::int32_t> trajectory_at;
  std::vector<std::int64_t> block_first;
  std::vector<double> trajectory_bounds, block_bounds;
  std::unordered_map<std::int64_t, std::int32_t> dense;  // the caller's id -> dense id
};

namespace {

template <int DIM>
PERCEPTCORE_INLINE double box_dist2(const double* query, const double* box, std::int64_t dim) {
  const std::int64_t n = DIM > 0 ? DIM : dim;
  double d = 0;
  for (std::int64_t j = 0; j < n; ++j) {
    const double gap = std::max(std::max(box[j] - query[j], query[j] - box[n + j]), 0.0);
    d += gap * gap;
  }
  return d;
}

// Per-thread scratch that outlives one query: the slot holding each trajectory (or -1) and the
// depth-first stack.
struct Scratch {
  std::vector<std::int32_t> slot_of;
  std::vector<std::int64_t> slot_trajectory;
  std::vector<std::pair<double, std::int32_t>> stack;  // the tree's nodes, or the trajectories by bound
  std::int64_t work = 0;  // coordinates the searches read, for the choice between them
};

// One query's search: keeps the k nearest trajectories, each with its nearest point measured
// so far, in slots sorted by distance; worst_ is the k-th slot's distance once all are filled.
template <int DIM>
class DistinctSearch {
 public:
  DistinctSearch(const NeighborIndex::Layout& layout, const double* query, std::int64_t k,
                 std::int32_t excluded, std::int64_t* indices, double* dist2, Scratch& scratch)
      : L_(layout),
        query_(query),
        dim_(DIM > 0 ? DIM : layout.dim),
        k_(k),
        excluded_(excluded),
        indices_(indices),
        dist2_(dist2),
        slot_of_(scratch.slot_of.data()),
        trajectory_(scratch.slot_trajectory.data()),
        stack_(scratch.stack),
        work_(scratch.work) {}

  PERCEPTCORE_INLINE void run() {
    if (L_.by_trajectories) {
      by_trajectories();
    } else {
      by_tree();
    }
    // Hand back the slots' points by the caller's indices, and leave slot_of clean.
    for (std::int64_t j = 0; j < count_; ++j) {
      slot_of_[trajectory_[j]] = -1;
      indices_[j] = L_.original_index[static_cast<std::size_t>(indices_[j])];
    }
  }

 private:
  // Every trajectory's bound first; then the trajectories, nearest bound first, each while its
  // bound is below the k-th trajectory's distance, their chunks a leaf's worth at a time.
  PERCEPTCORE_INLINE void by_trajectories() {
    stack_.clear();
    const auto blocks = static_cast<std::int64_t>(L_.block_first.size()) - 1;
    const auto trajectories = static_cast<std::int64_t>(L_.trajectory_at.size());
    bounds(L_.block_bounds.data(), blocks + kBoxPad, 0, blocks, [&](double d, std::int64_t b) {
      stack_.emplace_back(d, static_cast<std::int32_t>(-1 - b));
    });
    std::make_heap(stack_.begin(), stack_.end(), std::greater<>());
    const auto chunks = static_cast<std::int64_t>(L_.info.size());
    while (!stack_.empty() && stack_.front().first < worst_) {
      std::pop_heap(stack_.begin(), stack_.end(), std::greater<>());
      const std::int32_t code = stack_.back().second;
      stack_.pop_back();
      if (code < 0) {  // a block: its trajectories join the heap
        const auto b = static_cast<std::size_t>(-1 - code);
        bounds(L_.trajectory_bounds.data(), trajectories + kBoxPad, L_.block_first[b], L_.block_first[b + 1],
               [&](double d, std::int64_t p) {
                 if (L_.trajectory_at[static_cast<std::size_t>(p)] == excluded_) return;
                 stack_.emplace_back(d, static_cast<std::int32_t>(p));
                 std::push_heap(stack_.begin(), stack_.end(), std::greater<>());
               });
        continue;
      }
      const auto t = static_cast<std::size_t>(L_.trajectory_at[static_cast<std::size_t>(code)]);
      const std::int64_t last = L_.first_chunk[t + 1];
      for (std::int64_t c = L_.first_chunk[t]; c < last; c += kLeafChunks) {
        leaf(L_.trajectory_low.data() + c, L_.trajectory_high.data() + c, chunks,
             std::min<std::int64_t>(kLeafChunks, last - c), L_.by_trajectory.data() + c);
      }
    }
  }

  // Entries [first, last) of a bounds table with `stride` columns, four at a time as in leaf():
  // each one's bound, the larger of its box's and its ball's squared distances, to found(d, i).
  template <class Found>
  PERCEPTCORE_INLINE void bounds(const double* rows, std::int64_t stride, std::int64_t first,
                                 std::int64_t last, Found&& found) {
    using Lanes = double __attribute__((vector_size(kBoxPad * sizeof(double))));
    work_ += (last - first) * (3 * dim_ + 1);
    for (std::int64_t i = first; i < last; i += kBoxPad) {
      Lanes box = {}, ball = {}, lo, hi, centre, radius;
      for (std::int64_t j = 0; j < dim_; ++j) {
        std::memcpy(&lo, rows + j * stride + i, sizeof(Lanes));
        std::memcpy(&hi, rows + (dim_ + j) * stride + i, sizeof(Lanes));
        std::memcpy(&centre, rows + (2 * dim_ + j) * stride + i, sizeof(Lanes));
        const Lanes below = lo - query_[j], above = query_[j] - hi, v = query_[j] - centre;
        Lanes gap = below > above ? below : above;
        gap = gap > 0.0 ? gap : 0.0;
        box += gap * gap;
        ball += v * v;
      }
      std::memcpy(&radius, rows + 3 * dim_ * stride + i, sizeof(Lanes));
      for (std::int64_t lane = 0; lane < kBoxPad && i + lane < last; ++lane) {
        // The square root rounds: less a relative 1e-12, the ball's bound never exceeds a true distance.
        const double outside = std::sqrt(ball[lane]) * (1 - 1e-12) - radius[lane];
        found(std::max(box[lane], outside > 0 ? outside * outside : 0.0), i + lane);
      }
    }
  }

  // Depth first, nearer child first, pruning by the boxes.
  PERCEPTCORE_INLINE void by_tree() {
    stack_.clear();
    stack_.emplace_back(0.0, 0);
    while (!stack_.empty()) {
      const auto [d, index] = stack_.back();
      stack_.pop_back();
      if (d >= worst_) continue;
      const Node& node = L_.nodes[static_cast<std::size_t>(index)];
      if (node.child1 < 0) {
        const auto chunks = static_cast<std::int64_t>(L_.info.size());
        leaf(L_.low.data() + node.first, L_.high.data() + node.first, chunks, node.last - node.first, nullptr,
             node.first);
        continue;
      }
      work_ += 4 * dim_;
      const double d1 = box_dist2<DIM>(query_, node_box(node.child1), dim_);
      const double d2 = box_dist2<DIM>(query_, node_box(node.child2), dim_);
      if (d1 <= d2) {
        stack_.emplace_back(d2, node.child2);
        stack_.emplace_back(d1, node.child1);
      } else {
        stack_.emplace_back(d1, node.child1);
        stack_.emplace_back(d2, node.child2);
      }
    }
  }

  PERCEPTCORE_INLINE const double* node_box(std::int32_t i) const {
    return L_.node_box.data() + static_cast<std::int64_t>(i) * 2 * dim_;
  }

  // n <= kLeafChunks chunks whose boxes are low/high[j * stride + i] (dimension j, chunk i):
  // chunk ids[i], or first + i where ids is null. Their box distances together, four at a time
  // in GCC's generic vectors from the dimension-major boxes, then the near ones one by one. (Left
  // to itself, GCC kept the AVX2 clone of this loop scalar, with a branch per coordinate.) The
  // last vector may reach past the n, into the next chunks or the padding: read, not used.
  PERCEPTCORE_INLINE void leaf(const double* low, const double* high, std::int64_t stride, std::int64_t n,
                               const std::int32_t* ids, std::int32_t first = 0) {
    using Lanes = double __attribute__((vector_size(kBoxPad * sizeof(double))));
    double bound[kLeafChunks];
    work_ += 2 * dim_ * n;
    std::int64_t i = 0;
    for (; i < n; i += kBoxPad) {
      Lanes sum = {};
      for (std::int64_t j = 0; j < dim_; ++j) {
        Lanes lo, hi;
        std::memcpy(&lo, low + j * stride + i, sizeof(Lanes));
        std::memcpy(&hi, high + j * stride + i, sizeof(Lanes));
        const Lanes below = lo - query_[j], above = query_[j] - hi;
        Lanes gap = below > above ? below : above;
        gap = gap > 0.0 ? gap : 0.0;
        sum += gap * gap;
      }
      std::memcpy(bound + i, &sum, sizeof(Lanes));
    }
    // The near ones listed without a branch first (faster than a branch per chunk); worst_
    // only shrinks, so the list holds every chunk still near.
    std::int32_t near[kLeafChunks];
    std::int64_t count = 0;
    for (i = 0; i < n; ++i) {
      near[count] = static_cast<std::int32_t>(i);
      count += bound[i] < worst_;
    }
    for (std::int64_t c = 0; c < count; ++c) {
      const std::int32_t at = near[c];
      if (bound[at] < worst_) chunk(ids != nullptr ? ids[at] : first + at, bound[at]);
    }
  }

  PERCEPTCORE_INLINE void chunk(std::int32_t c, double bound) {
    const ChunkInfo& info = L_.info[static_cast<std::size_t>(c)];
    if (info.trajectory == excluded_) return;
    const std::int32_t slot = slot_of_[info.trajectory];
    double best = slot >= 0 ? dist2_[slot] : worst_;
    if (bound >= best) return;
    work_ += 2 * dim_;
    // The capsule: no point is nearer than the segment less rho, nor than the line less rho.
    const double* centre = L_.line.data() + static_cast<std::int64_t>(c) * 2 * dim_;
    const double* direction = centre + dim_;
    double t = 0, r2 = 0;
    for (std::int64_t j = 0; j < dim_; ++j) {
      const double v = query_[j] - centre[j];
      t += v * direction[j];
      r2 += v * v;
    }
    // Both differences cancel when the query is far from the chunk: less a few roundings of
    // r2, they never bound above a true distance.
    const double slack = 8 * std::numeric_limits<double>::epsilon() * r2;
    const double tc = std::min(std::max(t, info.t_low), info.t_high);
    const double gap = std::sqrt(std::max(r2 - 2 * t * tc + tc * tc - slack, 0.0)) - info.rho;
    if (gap > 0 && gap * gap >= best) return;
    const double off = std::sqrt(std::max(r2 - t * t - slack, 0.0)) - info.rho;
    const double off2 = off > 0 ? off * off : 0.0;
    // Scan outwards from the query's position along the line, each side until its distance
    // along the line alone (with off2) is too far.
    const std::int64_t stride = 1 + dim_;
    const double* base = L_.points.data() + info.begin * stride;
    std::int64_t hi = 0;
    while (hi < info.size && base[hi * stride] < t) ++hi;
    std::int64_t best_point = -1;
    for (std::int64_t p = hi; p < info.size; ++p) {
      const double s = base[p * stride] - t;
      if (s * s + off2 >= best) break;
      const double d = point_dist2(base + p * stride + 1);
      if (d < best) {
        best = d;
        best_point = p;
      }
    }
    for (std::int64_t p = hi - 1; p >= 0; --p) {
      const double s = t - base[p * stride];
      if (s * s + off2 >= best) break;
      const double d = point_dist2(base + p * stride + 1);
      if (d < best) {
        best = d;
        best_point = p;
      }
    }
    if (best_point >= 0) place(slot, info.trajectory, best, info.begin + best_point);
  }

  PERCEPTCORE_INLINE double point_dist2(const double* x) {
    work_ += dim_;
    double d = 0;
    for (std::int64_t j = 0; j < dim_; ++j) {
      const double diff = query_[j] - x[j];
      d += diff * diff;
    }
    return d;
  }

  // Puts trajectory traj at distance d: into its own slot (if held), a new one, or the last.
  PERCEPTCORE_INLINE void place(std::int32_t slot, std::int32_t traj, double d, std::int64_t point) {
    if (slot < 0) {
      if (count_ < k_) {
        slot = static_cast<std::int32_t>(count_++);
      } else {
        slot = static_cast<std::int32_t>(k_ - 1);
        slot_of_[trajectory_[slot]] = -1;
      }
    }
    while (slot > 0 && dist2_[slot - 1] > d) {
      dist2_[slot] = dist2_[slot - 1];
      indices_[slot] = indices_[slot - 1];
      trajectory_[slot] = trajectory_[slot - 1];
      slot_of_[trajectory_[slot]] = slot;
      --slot;
    }
    dist2_[slot] = d;
    indices_[slot] = point;
    trajectory_[slot] = traj;
    slot_of_[traj] = slot;
    if (count_ == k_) worst_ = dist2_[k_ - 1];
  }

  const NeighborIndex::Layout& L_;
  const double* query_;
  std::int64_t dim_;
  std::int64_t k_;
  std::int32_t excluded_;
  std::int64_t* indices_;
  double* dist2_;
  std::int32_t* slot_of_;
  std::int64_t* trajectory_;
  std::vector<std::pair<double, std::int32_t>>& stack_;
  std::int64_t& work_;
  std::int64_t count_ = 0;
  double worst_ = std::numeric_limits<double>::infinity();
};

template <int DIM>
PERCEPTCORE_INLINE void search_rows(const NeighborIndex::Layout& L, const double* queries,
                        const std::int64_t* rows, std::int64_t n, std::int64_t k,
                        const std::int32_t* excluded, std::int64_t* indices, double* dist2,
                        Scratch& scratch) {
  for (std::int64_t r = 0; r < n; ++r) {
    const std::int64_t q = rows[r];
    std::int64_t* row_indices = indices + q * k;
    double* row_dist2 = dist2 + q * k;
    std::fill(row_indices, row_indices + k, std::int64_t{-1});
    std::fill(row_dist2, row_dist2 + k, std::numeric_limits<double>::infinity());
    DistinctSearch<DIM>(L, queries + q * L.dim, k, excluded[q], row_indices, row_dist2, scratch).run();
  }
}

// The queries rows[0:n], each answered in full; compiled for the machine's vector units.
PERCEPTCORE_CLONES void search_all(const NeighborIndex::Layout& L, const double* queries,
                                   const std::int64_t* rows, std::int64_t n, std::int64_t k,
                                   const std::int32_t* excluded, std::int64_t* indices,
                                   double* dist2, Scratch& scratch) {
  switch (L.dim) {
    case 1: return search_rows<1>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
    case 2: return search_rows<2>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
    case 3: return search_rows<3>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
    case 4: return search_rows<4>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
    case 5: return search_rows<5>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
    case 6: return search_rows<6>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
    case 7: return search_rows<7>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
    case 8: return search_rows<8>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
    default: return search_rows<-1>(L, queries, rows, n, k, excluded, indices, dist2, scratch);
  }
}

// A Morton (Z-order) permutation of n points [n, dim]: neighbours in space end up near each
// other in the permutation.
std::vector<std::int64_t> morton_order(const double* points, std::int64_t n, std::int64_t dim) {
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

// The principal line of a group of points: their mean, their principal direction (unit), the
// span of their positions along it, and the farthest any of them lies from it.
struct Line {
  Eigen::VectorXd centre, direction;
  double t_low = 0, t_high = 0, rho = 0;
};

Line fit_line(const double* points, std::int64_t dim, const std::int64_t* ids, std::size_t n) {
  Eigen::MatrixXd x(static_cast<Eigen::Index>(n), dim);
  for (std::size_t i = 0; i < n; ++i) {
    x.row(static_cast<Eigen::Index>(i)) = Eigen::Map<const Eigen::RowVectorXd>(points + ids[i] * dim, dim);
  }
  Line line;
  line.centre = x.colwise().mean().transpose();
  x.rowwise() -= line.centre.transpose();
  line.direction = Eigen::VectorXd::Unit(dim, 0);
  if (n > 1) {
    const Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> eig(x.transpose() * x);
    if (eig.info() == Eigen::Success) line.direction = eig.eigenvectors().col(dim - 1).normalized();
  }
  const Eigen::VectorXd t = x * line.direction;
  line.t_low = t.minCoeff();
  line.t_high = t.maxCoeff();
  line.rho = std::sqrt((x - t * line.direction.transpose()).rowwise().squaredNorm().maxCoeff());
  return line;
}

// Splits points[ids[lo:hi]] (one trajectory's) by recursive median splits along the widest axis
// until a piece has at most max_points points within `cap` of its principal line (or is a single
// point). Appends each piece's ids to `out`, its end to `ends` and its line to `lines`.
void split_chunks(const double* points, std::int64_t dim, std::vector<std::int64_t>& ids,
                  std::size_t lo, std::size_t hi, std::size_t max_points, double cap,
                  std::vector<std::int64_t>& out, std::vector<std::int64_t>& ends,
                  std::vector<Line>& lines) {
  if (hi - lo <= max_points) {
    Line line = fit_line(points, dim, ids.data() + lo, hi - lo);
    if (hi - lo == 1 || line.rho <= cap) {
      out.insert(out.end(), ids.begin() + lo, ids.begin() + hi);
      ends.push_back(static_cast<std::int64_t>(out.size()));
      lines.push_back(std::move(line));
      return;
    }
  }
  std::int64_t axis = 0;
  double widest = -1;
  for (std::int64_t d = 0; d < dim; ++d) {
    double a = std::numeric_limits<double>::infinity(), b = -a;
    for (std::size_t i = lo; i < hi; ++i) {
      a = std::min(a, points[ids[i] * dim + d]);
      b = std::max(b, points[ids[i] * dim + d]);
    }
    if (b - a > widest) {
      widest = b - a;
      axis = d;
    }
  }
  const std::size_t mid = lo + (hi - lo) / 2;
  std::nth_element(ids.begin() + lo, ids.begin() + mid, ids.begin() + hi,
                   [&](std::int64_t a, std::int64_t b) {
                     return points[a * dim + axis] < points[b * dim + axis];
                   });
  split_chunks(points, dim, ids, lo, mid, max_points, cap, out, ends, lines);
  split_chunks(points, dim, ids, mid, hi, max_points, cap, out, ends, lines);
}

// Copies nanoflann's tree below `node` into layout.nodes (depth first) and returns its index;
// a leaf's chunks are [first, last) of the tree's leaf order, and every box holds its chunks.
template <class TreeNode>
std::int32_t flatten(const TreeNode* node, NeighborIndex::Layout& layout) {
  const auto index = static_cast<std::int32_t>(layout.nodes.size());
  const std::int64_t dim = layout.dim;
  layout.nodes.push_back(Node{-1, -1, 0, 0});
  layout.node_box.resize(layout.node_box.size() + 2 * dim);
  std::fill(layout.node_box.end() - 2 * dim, layout.node_box.end() - dim, std::numeric_limits<double>::infinity());
  std::fill(layout.node_box.end() - dim, layout.node_box.end(), -std::numeric_limits<double>::infinity());
  auto grow = [&](std::int64_t d, double low, double high) {
    double* own = layout.node_box.data() + static_cast<std::int64_t>(index) * 2 * dim;
    own[d] = std::min(own[d], low);
    own[dim + d] = std::max(own[dim + d], high);
  };
  if (node->child1 == nullptr) {
    const auto first = static_cast<std::int32_t>(node->node_type.lr.left);
    const auto last = static_cast<std::int32_t>(node->node_type.lr.right);
    // The search keeps a leaf's bounds on the stack.
    if (last - first > static_cast<std::int32_t>(kLeafChunks)) {
      throw std::logic_error("nanoflann made a leaf larger than asked for");
    }
    layout.nodes[index].first = first;
    layout.nodes[index].last = last;
    const auto chunks = static_cast<std::int64_t>(layout.info.size());
    for (std::int32_t c = first; c < last; ++c) {
      for (std::int64_t d = 0; d < dim; ++d) grow(d, layout.low[d * chunks + c], layout.high[d * chunks + c]);
    }
    return index;
  }
  const std::int32_t a = flatten(node->child1, layout);
  const std::int32_t b = flatten(node->child2, layout);
  layout.nodes[index].child1 = a;
  layout.nodes[index].child2 = b;
  for (const std::int32_t child : {a, b}) {
    const double* box = layout.node_box.data() + static_cast<std::int64_t>(child) * 2 * dim;
    for (std::int64_t d = 0; d < dim; ++d) grow(d, box[d], box[dim + d]);
  }
  return index;
}

// The positions of nanoflann's tree below `node`, leaf by leaf: layout.trajectory_at and the
// blocks' bounds in it, layout.block_first.
template <class TreeNode, class Order>
void collect_blocks(const TreeNode* node, const Order& order, NeighborIndex::Layout& layout) {
  if (node->child1 != nullptr) {
    collect_blocks(node->child1, order, layout);
    collect_blocks(node->child2, order, layout);
    return;
  }
  if (layout.block_first.empty()) layout.block_first.push_back(0);
  for (auto i = node->node_type.lr.left; i < node->node_type.lr.right; ++i) {
    layout.trajectory_at.push_back(static_cast<std::int32_t>(order[i]));
  }
  layout.block_first.push_back(static_cast<std::int64_t>(layout.trajectory_at.size()));
}

// A bounds table of `count` entries whose boxes, until set, hold nothing.
std::vector<double> empty_bounds(std::int64_t dim, std::int64_t count) {
  const std::int64_t stride = count + kBoxPad;
  std::vector<double> table((3 * dim + 1) * stride, 0.0);
  std::fill(table.begin(), table.begin() + dim * stride, std::numeric_limits<double>::infinity());
  std::fill(table.begin() + dim * stride, table.begin() + 2 * dim * stride,
            -std::numeric_limits<double>::infinity());
  return table;
}

// Entry i of a bounds table of `count` entries; the radius rounded up, so that the ball never
// bounds above a true distance.
void set_bounds(std::vector<double>& table, std::int64_t dim, std::int64_t count, std::int64_t i,
                const Eigen::VectorXd& low, const Eigen::VectorXd& high, const Eigen::VectorXd& centre,
                double radius) {
  const std::int64_t stride = count + kBoxPad;
  for (std::int64_t d = 0; d < dim; ++d) {
    table[d * stride + i] = low[d];
    table[(dim + d) * stride + i] = high[d];
    table[(2 * dim + d) * stride + i] = centre[d];
  }
  table[3 * dim * stride + i] = radius * (1 + 1e-9) + 1e-12;
}

}  // namespace

NeighborIndex::NeighborIndex(const double* states, const std::int64_t* trajectory,
                             std::int64_t num_points, std::int64_t dim, Search search)
    : num_points_(num_points), dim_(dim), layout_(std::make_unique<Layout>()) {
  if (num_points < 1) throw std::invalid_argument("NeighborIndex needs at least one point");
  if (dim < 1) throw std::invalid_argument("NeighborIndex needs dim >= 1");
  Layout& L = *layout_;
  L.dim = dim;
  // Group the points by trajectory (dense ids in order of first appearance), then chunk each.
  std::vector<std::vector<std::int64_t>> members;
  for (std::int64_t i = 0; i < num_points; ++i) {
    const auto [it, added] = L.dense.emplace(trajectory[i], static_cast<std::int32_t>(members.size()));
    if (added) members.emplace_back();
    members[static_cast<std::size_t>(it->second)].push_back(i);
  }
  num_trajectories_ = static_cast<std::int64_t>(members.size());
  // A chunk may stray from its line by a quarter of the length of a typical 8-point piece:
  // along a straight trajectory chunks grow to kChunk points, along a winding one they stay
  // short enough for the capsule to bound them tightly.
  std::vector<std::int64_t> order, ends;
  std::vector<std::int32_t> chunk_trajectory;
  std::vector<Line> lines;
  auto chunk_all = [&](std::size_t max_points, double cap) {
    order.clear();
    ends.clear();
    chunk_trajectory.clear();
    lines.clear();
    for (std::size_t t = 0; t < members.size(); ++t) {
      const std::size_t before = ends.size();
      split_chunks(states, dim, members[t], 0, members[t].size(), max_points, cap, order, ends, lines);
      chunk_trajectory.insert(chunk_trajectory.end(), ends.size() - before, static_cast<std::int32_t>(t));
    }
  };
  chunk_all(8, std::numeric_limits<double>::infinity());
  std::vector<double> lengths;
  for (const Line& line : lines) lengths.push_back(line.t_high - line.t_low);
  std::nth_element(lengths.begin(), lengths.begin() + lengths.size() / 2, lengths.end());
  chunk_all(kChunk, 0.25 * lengths[lengths.size() / 2]);

  const auto num_chunks = static_cast<std::int64_t>(ends.size());
  std::vector<double> centres(num_chunks * dim);
  for (std::int64_t c = 0; c < num_chunks; ++c) {
    Eigen::Map<Eigen::VectorXd>(centres.data() + c * dim, dim) = lines[c].centre;
  }
  const CentreCloud cloud{centres.data(), num_chunks, dim};
  const CentreTree tree(static_cast<std::size_t>(dim), cloud,
                        nanoflann::KDTreeSingleIndexAdaptorParams(kLeafChunks));

  // Lay the chunks out in the order of the tree's leaves, each one's points contiguous and
  // sorted along its line.
  L.info.resize(num_chunks);
  L.line.resize(num_chunks * 2 * dim);
  L.low.assign(num_chunks * dim + kBoxPad, std::numeric_limits<double>::infinity());
  L.high.assign(num_chunks * dim + kBoxPad, -std::numeric_limits<double>::infinity());
  L.points.resize(num_points * (1 + dim));
  L.original_index.resize(num_points);
  const auto& chunk_order = leaf_order(tree);
  std::int64_t written = 0;
  std::vector<std::pair<double, std::int64_t>> along;
  for (std::int64_t c = 0; c < num_chunks; ++c) {
    const auto from = static_cast<std::int64_t>(chunk_order[c]);
    const Line& line = lines[from];
    Eigen::Map<Eigen::VectorXd>(L.line.data() + c * 2 * dim, dim) = line.centre;
    Eigen::Map<Eigen::VectorXd>(L.line.data() + c * 2 * dim + dim, dim) = line.direction;
    along.clear();
    for (std::int64_t p = from == 0 ? 0 : ends[from - 1]; p < ends[from]; ++p) {
      const Eigen::Map<const Eigen::VectorXd> x(states + order[p] * dim, dim);
      along.emplace_back((x - line.centre).dot(line.direction), order[p]);
    }
    std::sort(along.begin(), along.end());
    const std::int64_t begin = written;
    for (const auto& [t, i] : along) {
      double* row = L.points.data() + written * (1 + dim);
      row[0] = t;
      std::copy(states + i * dim, states + (i + 1) * dim, row + 1);
      L.original_index[written] = i;
      for (std::int64_t d = 0; d < dim; ++d) {
        L.low[d * num_chunks + c] = std::min(L.low[d * num_chunks + c], row[1 + d]);
        L.high[d * num_chunks + c] = std::max(L.high[d * num_chunks + c], row[1 + d]);
      }
      ++written;
    }
    // rho rounded up, so that the capsule never bounds above a true distance.
    L.info[c] = ChunkInfo{chunk_trajectory[from], static_cast<std::int32_t>(written - begin), begin,
                          line.t_low, line.t_high, line.rho * (1 + 1e-9) + 1e-12};
  }
  flatten(root_of(tree), L);

  // The search by trajectories: the same chunks, grouped by trajectory.
  L.first_chunk.assign(members.size() + 1, 0);
  for (const ChunkInfo& info : L.info) ++L.first_chunk[static_cast<std::size_t>(info.trajectory) + 1];
  std::partial_sum(L.first_chunk.begin(), L.first_chunk.end(), L.first_chunk.begin());
  L.by_trajectory.resize(num_chunks);
  L.trajectory_low.assign(num_chunks * dim + kBoxPad, std::numeric_limits<double>::infinity());
  L.trajectory_high.assign(num_chunks * dim + kBoxPad, -std::numeric_limits<double>::infinity());
  std::vector<std::int64_t> cursor(L.first_chunk.begin(), L.first_chunk.end() - 1);
  for (std::int64_t c = 0; c < num_chunks; ++c) {
    const std::int64_t at = cursor[static_cast<std::size_t>(L.info[c].trajectory)]++;
    L.by_trajectory[at] = static_cast<std::int32_t>(c);
    for (std::int64_t d = 0; d < dim; ++d) {
      L.trajectory_low[d * num_chunks + at] = L.low[d * num_chunks + c];
      L.trajectory_high[d * num_chunks + at] = L.high[d * num_chunks + c];
    }
  }
  // Each trajectory's box and ball, then the trajectories in blocks of nearby ones.
  const auto count = static_cast<std::int64_t>(members.size());
  Eigen::MatrixXd low(dim, count), high(dim, count), centre(dim, count);
  Eigen::VectorXd radius(count);
  for (std::int64_t t = 0; t < count; ++t) {
    const auto& ids = members[static_cast<std::size_t>(t)];
    Eigen::MatrixXd x(dim, static_cast<Eigen::Index>(ids.size()));
    for (std::size_t i = 0; i < ids.size(); ++i) {
      x.col(static_cast<Eigen::Index>(i)) = Eigen::Map<const Eigen::VectorXd>(states + ids[i] * dim, dim);
    }
    low.col(t) = x.rowwise().minCoeff();
    high.col(t) = x.rowwise().maxCoeff();
    centre.col(t) = x.rowwise().mean();
    radius[t] = std::sqrt((x.colwise() - centre.col(t)).colwise().squaredNorm().maxCoeff());
  }
  const CentreCloud trajectory_cloud{centre.data(), count, dim};
  const CentreTree blocks(static_cast<std::size_t>(dim), trajectory_cloud,
                          nanoflann::KDTreeSingleIndexAdaptorParams(kBlockTrajectories));
  collect_blocks(root_of(blocks), leaf_order(blocks), L);
  const auto num_blocks = static_cast<std::int64_t>(L.block_first.size()) - 1;
  L.trajectory_bounds = empty_bounds(dim, count);
  L.block_bounds = empty_bounds(dim, num_blocks);
  for (std::int64_t b = 0; b < num_blocks; ++b) {
    const std::int64_t first = L.block_first[b], last = L.block_first[b + 1];
    Eigen::VectorXd block_low = low.col(L.trajectory_at[first]);
    Eigen::VectorXd block_high = high.col(L.trajectory_at[first]);
    Eigen::VectorXd block_centre = Eigen::VectorXd::Zero(dim);
    for (std::int64_t p = first; p < last; ++p) {
      const std::int32_t t = L.trajectory_at[p];
      set_bounds(L.trajectory_bounds, dim, count, p, low.col(t), high.col(t), centre.col(t), radius[t]);
      block_low = block_low.cwiseMin(low.col(t));
      block_high = block_high.cwiseMax(high.col(t));
      block_centre += centre.col(t) / static_cast<double>(last - first);
    }
    double block_radius = 0;
    for (std::int64_t p = first; p < last; ++p) {
      const std::int32_t t = L.trajectory_at[p];
      block_radius = std::max(block_radius, (centre.col(t) - block_centre).norm() + radius[t]);
    }
    set_bounds(L.block_bounds, dim, num_blocks, b, block_low, block_high, block_centre, block_radius);
  }
  L.by_trajectories = search == Search::kAuto ? trajectories_search_faster(states, trajectory)
                                               : search == Search::kTrajectories;
}

bool NeighborIndex::trajectories_search_faster(const double* states, const std::int64_t* trajectory) {
  // Which search suits these points, by the coordinates each reads to answer some of them, each
  // excluding its own trajectory:
  // the tree where many trajectories pass near each other (few dimensions, or repeats of one
  // motion), the trajectories where most lie apart from each other (many dimensions). Both give
  // the same answers; a count, unlike a time, picks the same search on every machine.
  const std::int64_t count = std::min<std::int64_t>(kCalibrationQueries, num_points_);
  const std::int64_t k = std::min<std::int64_t>(kCalibrationK, num_trajectories_);
  std::vector<double> queries(count * dim_), dist2(count * k);
  std::vector<std::int64_t> exclude(count), indices(count * k);
  for (std::int64_t q = 0; q < count; ++q) {
    const std::int64_t i = q * num_points_ / count;
    std::copy(states + i * dim_, states + (i + 1) * dim_, queries.data() + q * dim_);
    exclude[q] = trajectory[i];
  }
  auto work = [&](bool by_trajectories) {
    layout_->by_trajectories = by_trajectories;
    return search(queries.data(), count, k, exclude.data(), indices.data(), dist2.data(), 1);
  };
  const std::int64_t by_tree = work(false);
  const std::int64_t by_trajectories = work(true);
  return by_trajectories < by_tree;
}

NeighborIndex::~NeighborIndex() = default;

bool NeighborIndex::searches_by_trajectories() const { return layout_->by_trajectories; }

void NeighborIndex::knn_distinct(const double* queries, std::int64_t num_queries, std::int64_t k,
                                 const std::int64_t* exclude, std::int64_t* indices,
                                 double* dist2, int num_threads) const {
  search(queries, num_queries, k, exclude, indices, dist2, num_threads);
}

std::int64_t NeighborIndex::search(const double* queries, std::int64_t num_queries, std::int64_t k,
                                   const std::int64_t* exclude, std::int64_t* indices, double* dist2,
                                   int num_threads) const {
  if (k < 1) throw std::invalid_argument("k must be >= 1");
  const Layout& L = *layout_;
  // Queries near each other in space go one after another, so each finds the last one's
  // chunks still in cache; a trajectory the index does not hold excludes nothing.
  const std::vector<std::int64_t> rows = morton_order(queries, num_queries, dim_);
  std::vector<std::int32_t> excluded(static_cast<std::size_t>(num_queries), -1);
  if (exclude != nullptr) {
    for (std::int64_t q = 0; q < num_queries; ++q) {
      const auto it = L.dense.find(exclude[q]);
      if (it != L.dense.end()) excluded[q] = it->second;
    }
  }
  std::atomic<std::int64_t> work{0};
  parallel_for(num_queries, num_threads, 16, [&](std::int64_t begin, std::int64_t end) {
    Scratch scratch;
    scratch.slot_of.assign(static_cast<std::size_t>(num_trajectories_), -1);
    scratch.slot_trajectory.resize(static_cast<std::size_t>(k));
    search_all(L, queries, rows.data() + begin, end - begin, k, excluded.data(), indices, dist2, scratch);
    work += scratch.work;
  });
  return work;
}

}  // namespace perceptcore
