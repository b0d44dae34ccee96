// perceptcore._core: thin pybind11 adapters over the C++ core. Every function takes C-contiguous
// NumPy arrays of the exact dtype (torch tensors arrive zero-copy through .numpy()), writes into
// output arrays the caller allocated, and releases the GIL while it computes. Argument checking
// for users lives in Python (perceptcore.ops); the checks here only keep the core memory-safe.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "perceptcore/kalman.hpp"
#include "perceptcore/knn.hpp"
#include "perceptcore/warp.hpp"

namespace py = pybind11;
using perceptcore::NeighborIndex;
using perceptcore::Padding;

namespace {

template <class T>
void require(const py::array& a, const char* name, std::vector<py::ssize_t> shape) {
  if (!a.dtype().is(py::dtype::of<T>())) {
    throw py::type_error(std::string(name) + ": wrong dtype " + std::string(py::str(a.dtype())));
  }
  if (!(a.flags() & py::array::c_style)) {
    throw std::invalid_argument(std::string(name) + ": must be C-contiguous");
  }
  if (a.ndim() != static_cast<py::ssize_t>(shape.size())) {
    throw std::invalid_argument(std::string(name) + ": wrong number of dimensions");
  }
  for (std::size_t i = 0; i < shape.size(); ++i) {
    if (shape[i] >= 0 && a.shape(static_cast<py::ssize_t>(i)) != shape[i]) {
      throw std::invalid_argument(std::string(name) + ": wrong shape");
    }
  }
}

template <class T>
const T* cdata(const py::array& a) {
  return static_cast<const T*>(a.data());
}
template <class T>
T* mdata(py::array& a) {
  if (!a.writeable()) throw std::invalid_argument("output array is read-only");
  return static_cast<T*>(a.mutable_data());
}

bool is_float32(const py::array& a) { return a.dtype().is(py::dtype::of<float>()); }

Padding to_padding(int padding) {
  if (padding != static_cast<int>(Padding::Border) && padding != static_cast<int>(Padding::Zeros)) {
    throw std::invalid_argument("padding must be 0 (border) or 1 (zeros)");
  }
  return static_cast<Padding>(padding);
}

void bind_knn(py::module_& m) {
  py::class_<NeighborIndex>(m, "NeighborIndex")
      .def(py::init([](const py::array& states, const py::array& trajectory, int search) {
             require<double>(states, "states", {-1, -1});
             require<std::int64_t>(trajectory, "trajectory", {states.shape(0)});
             if (search < 0 || search > 2) {
               throw std::invalid_argument("search must be 0 (auto), 1 (tree) or 2 (trajectories)");
             }
             return std::make_unique<NeighborIndex>(cdata<double>(states),
                                                    cdata<std::int64_t>(trajectory),
                                                    states.shape(0), states.shape(1),
                                                    static_cast<NeighborIndex::Search>(search));
           }),
           py::arg("states"), py::arg("trajectory"), py::arg("search") = 0)
      .def_property_readonly("searches_by_trajectories", &NeighborIndex::searches_by_trajectories)
      .def_property_readonly("size", &NeighborIndex::size)
      .def_property_readonly("dim", &NeighborIndex::dim)
      .def_property_readonly("num_trajectories", &NeighborIndex::num_trajectories)
      .def(
          "knn_distinct",
          [](const NeighborIndex& self, const py::array& queries, std::int64_t k,
             const std::optional<py::array>& exclude, py::array indices, py::array dist2,
             int num_threads) {
            if (k < 1) throw std::invalid_argument("k must be >= 1");
            require<double>(queries, "queries", {-1, self.dim()});
            const py::ssize_t rows = queries.shape(0);
            if (exclude) require<std::int64_t>(*exclude, "exclude", {rows});
            require<std::int64_t>(indices, "indices", {rows, k});
            require<double>(dist2, "dist2", {rows, k});
            const std::int64_t* ex = exclude ? cdata<std::int64_t>(*exclude) : nullptr;
            const double* q = cdata<double>(queries);
            std::int64_t* idx = mdata<std::int64_t>(indices);
            double* d2 = mdata<double>(dist2);
            py::gil_scoped_release release;
            self.knn_distinct(q, rows, k, ex, idx, d2, num_threads);
          },
          py::arg("queries"), py::arg("k"), py::arg("exclude"), py::arg("indices"),
          py::arg("dist2"), py::arg("num_threads"));
}

template <class T>
void warp_typed(const py::array& image, const py::array& flow, py::array& out, Padding padding,
                int num_threads) {
  const auto B = image.shape(0), C = image.shape(1), H = image.shape(2), W = image.shape(3);
  require<T>(image, "image", {B, C, H, W});
  require<T>(flow, "flow", {B, 2, H, W});
  require<T>(out, "out", {B, C, H, W});
  const T* i = cdata<T>(image);
  const T* f = cdata<T>(flow);
  T* o = mdata<T>(out);
  py::gil_scoped_release release;
  perceptcore::warp_bilinear<T>(i, f, o, B, C, H, W, padding, num_threads);
}

template <class T>
void warp_backward_typed(const py::array& grad_out, const py::array& image, const py::array& flow,
                         py::array& grad_image, py::array& grad_flow, Padding padding,
                         int num_threads) {
  const auto B = image.shape(0), C = image.shape(1), H = image.shape(2), W = image.shape(3);
  require<T>(grad_out, "grad_out", {B, C, H, W});
  require<T>(image, "image", {B, C, H, W});
  require<T>(flow, "flow", {B, 2, H, W});
  require<T>(grad_image, "grad_image", {B, C, H, W});
  require<T>(grad_flow, "grad_flow", {B, 2, H, W});
  const T* g = cdata<T>(grad_out);
  const T* i = cdata<T>(image);
  const T* f = cdata<T>(flow);
  T* gi = mdata<T>(grad_image);
  T* gf = mdata<T>(grad_flow);
  py::gil_scoped_release release;
  perceptcore::warp_bilinear_backward<T>(g, i, f, gi, gf, B, C, H, W, padding, num_threads);
}

template <class T>
void warp_jvp_typed(const py::array& image, const py::array& flow,
                    const std::optional<py::array>& image_tangent,
                    const std::optional<py::array>& flow_tangent, py::array& out, Padding padding,
                    int num_threads) {
  const auto B = image.shape(0), C = image.shape(1), H = image.shape(2), W = image.shape(3);
  require<T>(image, "image", {B, C, H, W});
  require<T>(flow, "flow", {B, 2, H, W});
  if (out.ndim() != 5) throw std::invalid_argument("out: wrong number of dimensions");
  const auto V = out.shape(0);
  require<T>(out, "out", {V, B, C, H, W});
  if (image_tangent) require<T>(*image_tangent, "image_tangent", {V, B, C, H, W});
  if (flow_tangent) require<T>(*flow_tangent, "flow_tangent", {V, B, 2, H, W});
  const T* i = cdata<T>(image);
  const T* f = cdata<T>(flow);
  const T* ti = image_tangent ? cdata<T>(*image_tangent) : nullptr;
  const T* tf = flow_tangent ? cdata<T>(*flow_tangent) : nullptr;
  T* o = mdata<T>(out);
  py::gil_scoped_release release;
  perceptcore::warp_bilinear_jvp<T>(i, f, ti, tf, o, V, B, C, H, W, padding, num_threads);
}

void check_rank(const py::array& a, const char* name, py::ssize_t ndim) {
  if (a.ndim() != ndim) throw std::invalid_argument(std::string(name) + ": wrong number of dimensions");
}

void bind_warp(py::module_& m) {
  m.def(
      "warp_bilinear",
      [](const py::array& image, const py::array& flow, py::array out, int padding,
         int num_threads) {
        check_rank(image, "image", 4);
        const Padding p = to_padding(padding);
        if (is_float32(image)) {
          warp_typed<float>(image, flow, out, p, num_threads);
        } else {
          warp_typed<double>(image, flow, out, p, num_threads);
        }
      },
      py::arg("image"), py::arg("flow"), py::arg("out"), py::arg("padding"),
      py::arg("num_threads"));
  m.def(
      "warp_bilinear_backward",
      [](const py::array& grad_out, const py::array& image, const py::array& flow,
         py::array grad_image, py::array grad_flow, int padding, int num_threads) {
        check_rank(image, "image", 4);
        const Padding p = to_padding(padding);
        if (is_float32(image)) {
          warp_backward_typed<float>(grad_out, image, flow, grad_image, grad_flow, p, num_threads);
        } else {
          warp_backward_typed<double>(grad_out, image, flow, grad_image, grad_flow, p, num_threads);
        }
      },
      py::arg("grad_out"), py::arg("image"), py::arg("flow"), py::arg("grad_image"),
      py::arg("grad_flow"), py::arg("padding"), py::arg("num_threads"));
  m.def(
      "warp_bilinear_jvp",
      [](const py::array& image, const py::array& flow,
         const std::optional<py::array>& image_tangent,
         const std::optional<py::array>& flow_tangent, py::array out, int padding,
         int num_threads) {
        check_rank(image, "image", 4);
        const Padding p = to_padding(padding);
        if (is_float32(image)) {
          warp_jvp_typed<float>(image, flow, image_tangent, flow_tangent, out, p, num_threads);
        } else {
          warp_jvp_typed<double>(image, flow, image_tangent, flow_tangent, out, p, num_threads);
        }
      },
      py::arg("image"), py::arg("flow"), py::arg("image_tangent"), py::arg("flow_tangent"),
      py::arg("out"), py::arg("padding"), py::arg("num_threads"));
  m.def("warp_kernel", &perceptcore::warp_kernel,
        "The float32 warp kernels this process uses: 'avx512', 'avx2' or 'portable'.");
}

template <class T>
void kalman_typed(const py::array& mean, const py::array& cov, const py::array& jacobian,
                  const py::array& residual, const py::array& U, const py::array& s,
                  double sigma2, py::array& mean_out, py::array& cov_out, int num_threads) {
  check_rank(jacobian, "jacobian", 2);
  check_rank(U, "U", 2);
  const auto m = jacobian.shape(0), n = jacobian.shape(1), r = U.shape(1);
  require<T>(mean, "mean", {n});
  require<T>(cov, "cov", {n, n});
  require<T>(jacobian, "jacobian", {m, n});
  require<T>(residual, "residual", {m});
  require<T>(U, "U", {m, r});
  require<T>(s, "s", {r});
  require<T>(mean_out, "mean_out", {n});
  require<T>(cov_out, "cov_out", {n, n});
  const T *x = cdata<T>(mean), *P = cdata<T>(cov), *J = cdata<T>(jacobian);
  const T *res = cdata<T>(residual), *u = cdata<T>(U), *sv = cdata<T>(s);
  T* xo = mdata<T>(mean_out);
  T* Po = mdata<T>(cov_out);
  py::gil_scoped_release release;
  perceptcore::kalman_update_lowrank<T>(x, P, J, res, u, sv, sigma2, n, m, r, xo, Po,
                                        num_threads);
}

void bind_kalman(py::module_& m) {
  m.def(
      "kalman_update_lowrank",
      [](const py::array& mean, const py::array& cov, const py::array& jacobian,
         const py::array& residual, const py::array& U, const py::array& s, double sigma2,
         py::array mean_out, py::array cov_out, int num_threads) {
        if (is_float32(jacobian)) {
          kalman_typed<float>(mean, cov, jacobian, residual, U, s, sigma2, mean_out, cov_out,
                              num_threads);
        } else {
          kalman_typed<double>(mean, cov, jacobian, residual, U, s, sigma2, mean_out, cov_out,
                               num_threads);
        }
      },
      py::arg("mean"), py::arg("cov"), py::arg("jacobian"), py::arg("residual"), py::arg("U"),
      py::arg("s"), py::arg("sigma2"), py::arg("mean_out"), py::arg("cov_out"),
      py::arg("num_threads"));
}

}  // namespace

PYBIND11_MODULE(_core, m) {
  m.doc() = "perceptcore's C++ core: trajectory-distinct kNN, bilinear warp, low-rank Kalman update";
  bind_knn(m);
  bind_warp(m);
  bind_kalman(m);
}
