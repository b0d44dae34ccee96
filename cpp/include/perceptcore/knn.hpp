// Exact k-nearest-neighbour search over joint states with at most one result per trajectory.
#pragma once

#include <cstdint>
#include <memory>

namespace perceptcore {

// An index over N points of dimension `dim`, each tagged with a trajectory id: each trajectory's
// points are grouped into short, thin pieces, found either by a KD-tree built by nanoflann over
// the pieces' centres or trajectory by trajectory, nearest first (knn.cpp says how). The index
// owns a copy of its points and ids, so the caller's buffers may go away after construction.
class NeighborIndex {
 public:
  // How the index searches: kAuto runs both searches on some of its own points and keeps the one
  // that read fewer coordinates; both give the same answers.
  enum class Search { kAuto, kTree, kTrajectories };

  NeighborIndex(const double* states, const std::int64_t* trajectory, std::int64_t num_points,
                std::int64_t dim, Search search = Search::kAuto);
  ~NeighborIndex();
  NeighborIndex(const NeighborIndex&) = delete;
  NeighborIndex& operator=(const NeighborIndex&) = delete;

  std::int64_t size() const { return num_points_; }
  std::int64_t dim() const { return dim_; }
  std::int64_t num_trajectories() const { return num_trajectories_; }

  // For each of the `num_queries` rows of `queries` [num_queries, dim], writes the k nearest
  // points by squared L2 distance, at most one per trajectory (the nearest of each), sorted by
  // distance, into indices/dist2 [num_queries, k]. `exclude` (nullable) [num_queries] names a
  // trajectory per query whose points are skipped. Unfilled slots get index -1 and dist2 +inf.
  void knn_distinct(const double* queries, std::int64_t num_queries, std::int64_t k,
                    const std::int64_t* exclude, std::int64_t* indices, double* dist2,
                    int num_threads) const;

  struct Layout;  // the pieces, their points and the tree, laid out for the search

  // Which search the index uses (knn.cpp says how each works): true for the one by
  // trajectories, false for the tree.
  bool searches_by_trajectories() const;

 private:
  bool trajectories_search_faster(const double* states, const std::int64_t* trajectory);
  // knn_distinct, returning the coordinates the search read.
  std::int64_t search(const double* queries, std::int64_t num_queries, std::int64_t k,
                      const std::int64_t* exclude, std::int64_t* indices, double* dist2,
                      int num_threads) const;

  std::int64_t num_points_;
  std::int64_t dim_;
  std::int64_t num_trajectories_;
  std::unique_ptr<Layout> layout_;
};

}  // namespace perceptcore
