// The C++ Ceres baseline for bench_ba.py: one BAL problem (uncompressed text, the format of
// shared/data/bal/README.md) solved by Ceres' Levenberg-Marquardt on one thread, no robust loss,
// with the iteration cap and tolerances `oaw ba` uses, so the two times compare the same work.
//
// Prints one JSON line {"cameras", "points", "observations", "initial_cost", "final_cost",
// "iterations", "seconds", "linear_solver"}; seconds = problem building + solving (file reading
// excluded), as `oaw ba` counts them. bench_ba.py compiles this file with g++ against libceres.

#include <ceres/ceres.h>
#include <ceres/rotation.h>

#include <chrono>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

namespace {

// BAL camera: Rodrigues rotation (3), translation (3), f, k1, k2. P = R X + t, p = -P / P.z,
// predicted = f (1 + k1 |p|^2 + k2 |p|^4) p.
struct BalReprojection {
  BalReprojection(double x, double y) : observed_x(x), observed_y(y) {}

  template <typename T>
  bool operator()(const T* camera, const T* point, T* residual) const {
    T p[3];
    ceres::AngleAxisRotatePoint(camera, point, p);
    p[0] += camera[3];
    p[1] += camera[4];
    p[2] += camera[5];
    const T xp = -p[0] / p[2];
    const T yp = -p[1] / p[2];
    const T r2 = xp * xp + yp * yp;
    const T radial = T(1.0) + r2 * (camera[7] + camera[8] * r2);
    residual[0] = camera[6] * radial * xp - T(observed_x);
    residual[1] = camera[6] * radial * yp - T(observed_y);
    return true;
  }

  double observed_x, observed_y;
};

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::cerr << "usage: ceres_bal PROBLEM.txt\n";
    return 2;
  }
  std::ifstream in(argv[1]);
  int n_cameras = 0, n_points = 0, n_obs = 0;
  if (!(in >> n_cameras >> n_points >> n_obs) || n_cameras <= 0 || n_points <= 0 || n_obs <= 0) {
    std::cerr << argv[1] << ": bad BAL header\n";
    return 2;
  }
  std::vector<int> cam_index(n_obs), point_index(n_obs);
  std::vector<double> obs(2 * n_obs), cameras(9 * n_cameras), points(3 * n_points);
  for (int i = 0; i < n_obs; ++i) {
    if (!(in >> cam_index[i] >> point_index[i] >> obs[2 * i] >> obs[2 * i + 1]) || cam_index[i] < 0 ||
        cam_index[i] >= n_cameras || point_index[i] < 0 || point_index[i] >= n_points) {
      std::cerr << argv[1] << ": bad observation " << i << "\n";
      return 2;
    }
  }
  for (double& v : cameras) {
    if (!(in >> v)) { std::cerr << argv[1] << ": truncated camera block\n"; return 2; }
  }
  for (double& v : points) {
    if (!(in >> v)) { std::cerr << argv[1] << ": truncated point block\n"; return 2; }
  }

  const auto start = std::chrono::steady_clock::now();
  ceres::Problem problem;
  for (int i = 0; i < n_obs; ++i) {
    auto* cost = new ceres::AutoDiffCostFunction<BalReprojection, 2, 9, 3>(
        new BalReprojection(obs[2 * i], obs[2 * i + 1]));
    problem.AddResidualBlock(cost, nullptr, &cameras[9 * cam_index[i]], &points[3 * point_index[i]]);
  }
  ceres::Solver::Options options;
  options.linear_solver_type = ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::SUITE_SPARSE)
                                   ? ceres::SPARSE_SCHUR
                                   : ceres::DENSE_SCHUR;
  options.minimizer_type = ceres::TRUST_REGION;
  options.trust_region_strategy_type = ceres::LEVENBERG_MARQUARDT;
  options.max_num_iterations = 50;
  options.function_tolerance = 1e-6;
  options.gradient_tolerance = 1e-10;
  options.parameter_tolerance = 1e-8;
  options.num_threads = 1;
  // points first in the Schur elimination (Ceres would find this order itself; stated for clarity)
  auto* order = new ceres::ParameterBlockOrdering;
  for (int j = 0; j < n_points; ++j) order->AddElementToGroup(&points[3 * j], 0);
  for (int c = 0; c < n_cameras; ++c) order->AddElementToGroup(&cameras[9 * c], 1);
  options.linear_solver_ordering.reset(order);
  ceres::Solver::Summary summary;
  ceres::Solve(options, &problem, &summary);
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  std::printf(
      "{\"cameras\": %d, \"points\": %d, \"observations\": %d, \"initial_cost\": %.9g, \"final_cost\": %.9g, "
      "\"iterations\": %d, \"seconds\": %.4f, \"linear_solver\": \"%s\"}\n",
      n_cameras, n_points, n_obs, summary.initial_cost, summary.final_cost,
      summary.num_successful_steps + summary.num_unsuccessful_steps, seconds,
      ceres::LinearSolverTypeToString(summary.linear_solver_type_used));
  return summary.IsSolutionUsable() ? 0 : 1;
}
