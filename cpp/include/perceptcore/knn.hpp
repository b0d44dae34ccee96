// Exact k-nearest-neighbour search over joint states with at most one result per trajectory.
#pragma once

#include <cstdint>
#include <memory>

namespace perceptcore {

// An index over N points of dimension `dim`, each tagged with a trajectory id: each trajectory's
// points are grouped into short, thin pieces, and a KD-tree built by nanoflann over the pieces'
// centres finds them (knn.cpp says how). The index owns a copy of its points and ids, so the caller's buffers may
// go away after construction.
class NeighborIndex {
 public:
  NeighborIndex(const double* states, const std::int64_t* trajectory, std::int64_t num_points,
                std::int64_t dim);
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

 private:
  std::int64_t num_points_;
  std::int64_t dim_;
  std::int64_t num_trajectories_;
  std::unique_ptr<Layout> layout_;
};

}  // namespace perceptcore
