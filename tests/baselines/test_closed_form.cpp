// Closed-form checks of the baseline building blocks: k-NN and Mahalanobis
// distances on hand examples, PCA reconstruction, k-means, MMD^2 (identical sets,
// shifted Gaussians vs the analytic value), ACE entropy of known histograms, SAFE
// pooling, aggregation, quantiles and the FAIL-Detect band's coverage.
#include <gtest/gtest.h>

#include <array>
#include <cmath>
#include <random>

#include "guard/baselines/embedding_scorers.h"
#include "guard/baselines/fiper.h"
#include "guard/baselines/grids.h"
#include "guard/baselines/safe.h"
#include "guard/baselines/stac.h"
#include "guard/baselines/thresholds.h"

using namespace guard::baselines;

TEST(Knn, HandExamples) {
  const std::vector<float> refs = {0, 0, 3, 4, 6, 8};
  const float q[2] = {0, 0};
  EXPECT_NEAR(knn_mean_distance(q, refs, 2, 1, KnnMetric::kEuclidean), 0.0, 1e-12);
  EXPECT_NEAR(knn_mean_distance(q, refs, 2, 2, KnnMetric::kEuclidean), 2.5, 1e-12);
  EXPECT_NEAR(knn_mean_distance(q, refs, 2, 3, KnnMetric::kEuclidean), 5.0, 1e-12);
  EXPECT_NEAR(knn_mean_distance(q, refs, 2, 10, KnnMetric::kEuclidean), 5.0, 1e-12);  // k clamped to N
  const float q2[2] = {3, 0};  // distances 3, 4, sqrt(9+64)
  EXPECT_NEAR(knn_mean_distance(q2, refs, 2, 2, KnnMetric::kEuclidean), 3.5, 1e-12);

  // cosine distance 1 - cos
  {
  const std::vector<float> refs = {2, 0, 0, 1, -1, 0};  // cos = 1, 0, -1 with q = (1, 0)
  const float q[2] = {1, 0};
  EXPECT_NEAR(knn_mean_distance(q, refs, 2, 1, KnnMetric::kCosine), 0.0, 1e-12);
  EXPECT_NEAR(knn_mean_distance(q, refs, 2, 2, KnnMetric::kCosine), 0.5, 1e-12);
  EXPECT_NEAR(knn_mean_distance(q, refs, 2, 3, KnnMetric::kCosine), 1.0, 1e-12);
  const float q45[2] = {1, 1};  // cos 45 deg to (2,0) and (0,1)
  EXPECT_NEAR(knn_mean_distance(q45, refs, 2, 1, KnnMetric::kCosine), 1.0 - std::sqrt(0.5), 1e-7);
  }
}

TEST(Mahalanobis, HandExamples) {
  // mean 0, population covariance diag(0.5, 2)
  const std::vector<float> rows = {1, 0, -1, 0, 0, 2, 0, -2};
  const auto g = fit_gaussian(rows, 2, 1e-4);
  EXPECT_NEAR(g.mean[0], 0.0, 1e-12);
  EXPECT_NEAR(g.mean[1], 0.0, 1e-12);
  const float x[2] = {1, 2};
  const double want = std::sqrt(1.0 / 0.5001 + 4.0 / 2.0001);
  EXPECT_NEAR(mahalanobis_distance(g, x), want, 1e-9);

  // the ridge makes a singular covariance finite
  {
  // the second coordinate is constant: covariance singular without the ridge
  const std::vector<float> rows = {1, 5, -1, 5, 2, 5, -2, 5};
  const auto g = fit_gaussian(rows, 2, 1e-4);
  const float x[2] = {0, 5.01f};
  // var1 = 2.5; d^2 = 0 / (2.5 + 1e-4) + 0.01^2 / 1e-4 = 1 (float rounding of 5.01 in the tolerance)
  EXPECT_NEAR(mahalanobis_distance(g, x), 1.0, 2e-3);
  }
}

TEST(Pca, ExactReconstructionInSubspace) {
  // 50 points in a 2-D affine subspace of R^5
  std::mt19937_64 gen(3);
  std::normal_distribution<double> n01;
  const double u[5] = {1, 2, 0, -1, 0.5}, v[5] = {0, 1, 1, 1, -2}, c[5] = {3, -1, 0, 2, 1};
  std::vector<float> rows;
  for (int i = 0; i < 50; ++i) {
    const double a = n01(gen) * 2, b = n01(gen);
    for (int j = 0; j < 5; ++j) rows.push_back(static_cast<float>(c[j] + a * u[j] + b * v[j]));
  }
  const auto p2 = fit_pca(rows, 5, 2);
  ASSERT_EQ(p2.dim, 2);
  for (int i = 0; i < 50; ++i) {
    const auto r = p2.reconstruct(rows.data() + i * 5);
    for (int j = 0; j < 5; ++j) EXPECT_NEAR(r[static_cast<std::size_t>(j)], rows[static_cast<std::size_t>(i * 5 + j)], 1e-4);
  }
  // components are orthonormal
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 2; ++b) {
      double dot = 0;
      for (int j = 0; j < 5; ++j) dot += p2.components[static_cast<std::size_t>(a * 5 + j)] * p2.components[static_cast<std::size_t>(b * 5 + j)];
      EXPECT_NEAR(dot, a == b ? 1.0 : 0.0, 1e-9);
    }
  // one component: the mean squared residual is the discarded eigenvalue (n-1)/n
  const auto p1 = fit_pca(rows, 5, 1);
  double err = 0.0;
  for (int i = 0; i < 50; ++i) {
    const auto r = p1.reconstruct(rows.data() + i * 5);
    for (int j = 0; j < 5; ++j) err += std::pow(r[static_cast<std::size_t>(j)] - rows[static_cast<std::size_t>(i * 5 + j)], 2);
  }
  EXPECT_NEAR(err / 50.0, p2.variances[1] * 49.0 / 50.0, 1e-3 * p2.variances[1]);
  EXPECT_GE(p2.variances[0], p2.variances[1]);
}

TEST(KMeans, RecoversSeparatedClusters) {
  std::mt19937_64 gen(1);
  std::normal_distribution<double> n01;
  const double centers[3][2] = {{0, 0}, {10, 0}, {0, 10}};
  std::vector<double> rows;
  for (int i = 0; i < 90; ++i)
    for (int j = 0; j < 2; ++j) rows.push_back(centers[i % 3][j] + 0.1 * n01(gen));
  const auto C = kmeans(rows, 2, 3, 100, 7);
  ASSERT_EQ(C.size(), 6u);
  for (const auto& c : centers) {
    double best = 1e9;
    for (int k = 0; k < 3; ++k) best = std::min(best, std::hypot(C[static_cast<std::size_t>(2 * k)] - c[0], C[static_cast<std::size_t>(2 * k + 1)] - c[1]));
    EXPECT_LT(best, 0.1);
  }
  EXPECT_EQ(kmeans(rows, 2, 3, 100, 7), C);  // deterministic for a seed
}

TEST(Mmd, ClosedForms) {
  std::mt19937_64 gen(2);
  std::normal_distribution<float> n01;
  std::vector<float> X(40 * 6);
  for (auto& x : X) x = n01(gen);
  EXPECT_NEAR(mmd2_rbf(X, X, 6, median_heuristic_gamma(X, X, 6)), 0.0, 1e-12);
  EXPECT_NEAR(mmd2_rbf(X, X, 6, 0.3), 0.0, 1e-12);

  // shifted Gaussians against the analytic value
  {
  // P = N(0, I_2), Q = N(delta, I_2), k = exp(-g ||x-y||^2):
  // E k(X,X') = (1+4g)^(-d/2) = c, E k(X,Y) = c exp(-g |delta|^2 / (1+4g));
  // E[biased V-statistic] = 2/B + 2 (1 - 1/B) c - 2 c exp(...)
  const int B = 1500, d = 2;
  const double g = 0.25, delta = 1.0;
  const double c = std::pow(1.0 + 4.0 * g, -d / 2.0), cxy = c * std::exp(-g * delta * delta / (1.0 + 4.0 * g));
  const double expected = 2.0 / B + 2.0 * (1.0 - 1.0 / B) * c - 2.0 * cxy;
  double mean = 0.0;
  for (int s = 0; s < 3; ++s) {
    std::mt19937_64 gen(100 + s);
    std::normal_distribution<float> n01;
    std::vector<float> X(B * d), Y(B * d);
    for (auto& x : X) x = n01(gen);
    for (int i = 0; i < B; ++i) {
      Y[static_cast<std::size_t>(i * d)] = n01(gen) + static_cast<float>(delta);
      Y[static_cast<std::size_t>(i * d + 1)] = n01(gen);
    }
    mean += mmd2_rbf(X, Y, d, g) / 3.0;
  }
  EXPECT_NEAR(expected, 2.0 * c - 2.0 * cxy, 2e-3);  // population MMD^2 = 0.1175
  EXPECT_NEAR(mean, expected, 0.012);              // ~4 standard errors
  }

  // median heuristic on hand examples
  {
  // three points on a line at 0, 1, 3 (X = {0, 1}, Y = {3}): squared distances 1, 9, 4 -> median 4
  const std::vector<float> X = {0, 1}, Y = {3};
  EXPECT_NEAR(median_heuristic_gamma(X, Y, 1), 1.0 / 8.0, 1e-12);
  // four points 0,1,2,4: squared distances 1,4,16,1,9,4 -> sorted 1,1,4,4,9,16 -> median 4
  const std::vector<float> X2 = {0, 1}, Y2 = {2, 4};
  EXPECT_NEAR(median_heuristic_gamma(X2, Y2, 1), 1.0 / 8.0, 1e-12);
  }
}

TEST(Ace, EntropyOfKnownHistograms) {
  const std::array<double, 3> o{0, 0, 0}, cell{1, 1, 1};
  auto pts = [](std::vector<std::array<float, 3>> p) {
    std::vector<float> v;
    for (auto& a : p) v.insert(v.end(), a.begin(), a.end());
    return v;
  };
  // all 8 in one cell -> 0 bits
  auto same = pts({{0.1f, 0.1f, 0.1f}, {0.2f, 0.3f, 0.4f}, {0.5f, 0.5f, 0.5f}, {0.9f, 0.9f, 0.9f},
                   {0.1f, 0.9f, 0.1f}, {0.3f, 0.3f, 0.3f}, {0.7f, 0.2f, 0.6f}, {0.4f, 0.4f, 0.4f}});
  EXPECT_NEAR(grid_entropy_bits(same.data(), 8, o, cell), 0.0, 1e-12);
  // counts {4, 2, 1, 1} -> 1.75 bits
  auto h = pts({{0.1f, 0, 0}, {0.2f, 0, 0}, {0.3f, 0, 0}, {0.4f, 0, 0}, {1.5f, 0, 0}, {1.6f, 0, 0}, {0, 2.5f, 0}, {0, 0, 3.5f}});
  EXPECT_NEAR(grid_entropy_bits(h.data(), 8, o, cell), 1.75, 1e-12);
  // 8 distinct cells -> 3 bits
  std::vector<float> d;
  for (int i = 0; i < 8; ++i) d.insert(d.end(), {static_cast<float>(i) + 0.5f, 0.5f, 0.5f});
  EXPECT_NEAR(grid_entropy_bits(d.data(), 8, o, cell), 3.0, 1e-12);
  // negative coordinates bin below the origin (floor)
  auto neg = pts({{-0.5f, 0, 0}, {0.5f, 0, 0}});
  EXPECT_NEAR(grid_entropy_bits(neg.data(), 2, o, cell), 1.0, 1e-12);
  // ACE over a chunk of H = 2 steps: step 0 has 1 bit, step 1 has 0 bits -> 0.5
  // samples (B=2, H=2, 3): b0 = [(0.5,0,0), (0.5,0,0)], b1 = [(1.5,0,0), (0.6,0,0)]
  const std::vector<float> chunk = {0.5f, 0, 0, 0.5f, 0, 0, 1.5f, 0, 0, 0.6f, 0, 0};
  EXPECT_NEAR(action_chunk_entropy(chunk.data(), 2, 2, o, cell), 0.5, 1e-12);
}

TEST(Safe, PoolingHandExample) {
  // (K=2, H=2, W=1): k0 = [1, 3], k1 = [5, 7] -> horizon means 2 and 6
  const float x[4] = {1, 3, 5, 7};
  EXPECT_EQ(pool_pre_velocity(x, 2, 2, 1, FlowPooling::kFirst), std::vector<float>({2}));
  EXPECT_EQ(pool_pre_velocity(x, 2, 2, 1, FlowPooling::kLast), std::vector<float>({6}));
  EXPECT_EQ(pool_pre_velocity(x, 2, 2, 1, FlowPooling::kMean), std::vector<float>({4}));
  EXPECT_EQ(pool_pre_velocity(x, 2, 2, 1, FlowPooling::kFirstLast), std::vector<float>({2, 6}));
  EXPECT_THROW(parse_flow_pooling("max"), std::invalid_argument);
}

TEST(Aggregation, CumsumRunningMeanWindow) {
  const std::vector<double> r = {1, 2, 3, 4};
  EXPECT_EQ(aggregate(r, Aggregation::kCumsum), std::vector<double>({1, 3, 6, 10}));
  EXPECT_EQ(aggregate(r, Aggregation::kRunningMean), std::vector<double>({1, 1.5, 2, 2.5}));
  EXPECT_EQ(aggregate(r, Aggregation::kRaw), r);
  EXPECT_EQ(windowed_sum(r, 2), std::vector<double>({1, 3, 5, 7}));
  EXPECT_EQ(windowed_sum(r, 10), std::vector<double>({1, 3, 6, 10}));
  EXPECT_DOUBLE_EQ(quantile({3, 1, 2, 4}, 0.5), 2.5);
  EXPECT_DOUBLE_EQ(quantile({3, 1, 2, 4}, 1.0), 4.0);
  EXPECT_DOUBLE_EQ(quantile({0, 10}, 0.95), 9.5);
  EXPECT_EQ(conformal_rank(19, 0.05), 19u);
  EXPECT_EQ(conformal_rank(99, 0.1), 90u);
  EXPECT_DOUBLE_EQ(max_quantile({{1, 5, 2}, {0, 3}}, 0.0), 3.0);
}

TEST(ModulationBand, HandExampleAndCoverage) {
  // two constant curves: one goes to the mean split, one to the band split
  const auto b = ModulationBand::fit({{1, 1, 1}, {3, 3, 3}}, {0.1, 0.3, 0});
  // mu = the mean-split curve, m = 1e-8 (zero residual), h = (x_band - mu)/m
  const double mu = b.mu()[0];
  ASSERT_TRUE(mu == 1.0 || mu == 3.0);
  EXPECT_NEAR(b.threshold(0), 4.0 - mu, 1e-6);  // the band passes through the other curve
  EXPECT_NEAR(b.threshold(100), b.threshold(2), 1e-12);  // last value beyond the calibration length

  // coverage: exceedance of fresh successes close to alpha (conformal: <= alpha on average)
  std::mt19937_64 gen(5);
  std::normal_distribution<double> n01;
  auto curve = [&]() {
    const double a = n01(gen);
    std::vector<double> c(30);
    for (int t = 0; t < 30; ++t) c[static_cast<std::size_t>(t)] = a + 0.05 * t + 0.3 * n01(gen);
    return c;
  };
  std::vector<std::vector<double>> cal;
  for (int i = 0; i < 400; ++i) cal.push_back(curve());
  const auto band = ModulationBand::fit(cal, {0.1, 0.3, 1});
  int exceed = 0;
  const int n_test = 2000;
  for (int i = 0; i < n_test; ++i) {
    const auto c = curve();
    bool e = false;
    for (std::size_t t = 0; t < c.size(); ++t) e = e || c[t] > band.threshold(t);
    exceed += e ? 1 : 0;
  }
  const double rate = static_cast<double>(exceed) / n_test;
  EXPECT_LT(rate, 0.16);
  EXPECT_GT(rate, 0.04);
}

TEST(GridsAndConfig, PublishedSizesAndErrors) {
  EXPECT_EQ(hyperparameter_grid("safe_lstm").size(), 3u * 4u * 4u * 3u);
  EXPECT_EQ(hyperparameter_grid("knn_cosine").size(), 6u);
  EXPECT_EQ(hyperparameter_grid("pca_kmeans").size(), 18u);
  EXPECT_EQ(hyperparameter_grid("guard").size(), 1u);
  EXPECT_THROW(hyperparameter_grid("nope"), std::invalid_argument);
  // every grid point is a valid configuration of its method
  for (const auto& m : scorer_methods())
    for (const auto& p : hyperparameter_grid(m)) EXPECT_NO_THROW(make_scorer(m, p)) << m << " " << p.dump();

  // config errors name the problem
  {
  try {
    make_scorer("knn_euclidean", {{"k", 0}, {"bogus", 1}});
    FAIL() << "expected a throw";
  } catch (const std::invalid_argument& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("bogus"), std::string::npos) << msg;
    EXPECT_NE(msg.find("k must be >= 1"), std::string::npos) << msg;
  }
  EXPECT_THROW(make_scorer("stac", {{"aggregation", "median"}}), std::invalid_argument);
  EXPECT_THROW(make_scorer("safe_mlp", {{"lr", "fast"}}), std::invalid_argument);
  EXPECT_THROW(make_scorer("unknown_method"), std::invalid_argument);
  }
}
