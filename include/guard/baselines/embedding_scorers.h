// Embedding-space detectors as evaluated in SAFE: every per-step embedding of the
// training split is kept per class (S: successful, F: failed rollouts); a query x_t
// scores s_t = d(x_t, S) - d(x_t, F) (two-sided, the default) or d(x_t, S), with an
// optional cumulative sum over t. Distances:
//   k-NN (Euclidean or cosine 1 - cos): mean of the k smallest distances;
//   Mahalanobis: sqrt((x - mu)^T (Sigma + 1e-4 I)^+ (x - mu)) per class;
//   PCA-KMeans: each class's own PCA, then k-means; distance to the nearest centroid in
//   that class's projected space (the reference code's use of the success PCA for both
//   terms is not reproduced).
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "guard/baselines/failure_scorer.h"

namespace guard::baselines {

// Distance of the k-NN detector.
enum class KnnMetric { kEuclidean, kCosine };

// Mean of the k smallest distances from q (D,) to the rows of refs (N, D) row-major
// (k clamped to N). Cosine distance = 1 - <q, r>/(|q||r|) (0-norm vectors get norm 1e-12).
double knn_mean_distance(const float* q, const std::vector<float>& refs, int dim, int k, KnnMetric metric);

// Per-class Gaussian for Mahalanobis: mean (D,) and the pseudo-inverse of Sigma + ridge I (D, D).
struct GaussianModel {
  std::vector<double> mean;     // (D,)
  std::vector<double> inv_cov;  // (D, D) row-major pseudo-inverse
};
// Fits mean and (population, n denominator) covariance + ridge I of rows (N, D), pseudo-inverted.
GaussianModel fit_gaussian(const std::vector<float>& rows, int dim, double ridge = 1e-4);
// sqrt((x - mean)^T inv_cov (x - mean)) (clamped at 0 inside the sqrt).
double mahalanobis_distance(const GaussianModel& g, const float* x);

// PCA basis of rows (N, D): mean (D,) and the top `dim` principal directions (dim, D).
struct PcaModel {
  int dim = 0;                      // kept components (<= min(D, N))
  std::vector<double> mean;         // (D,)
  std::vector<double> components;   // (dim, D) row-major, orthonormal rows, descending variance
  std::vector<double> variances;    // (dim,) eigenvalues of the covariance
  // Projects x (D,) to (dim,).
  std::vector<double> project(const float* x) const;
  // Reconstruction mean + C^T C (x - mean), (D,).
  std::vector<double> reconstruct(const float* x) const;
};
// Fits PCA keeping min(dim, D, N) components.
PcaModel fit_pca(const std::vector<float>& rows, int D, int dim);
// k-means++ initialisation + Lloyd iterations on rows (N, d) of doubles; returns (k', d)
// centroids with k' = min(k, N). Deterministic for a seed.
std::vector<double> kmeans(const std::vector<double>& rows, int d, int k, int max_iter, std::uint64_t seed);

// Settings shared by the embedding detectors.
struct EmbeddingScorerConfig {
  std::string stream = streams::kEmbedding;  // which stream (T, D) to read
  bool two_sided = true;         // s = d(x, S) - d(x, F); false: d(x, S) only
  bool cumulative = false;       // cumulative sum of s_t over t (chosen on the selection split)
  int k = 10;                    // k-NN neighbours, {1, 5, 10}
  KnnMetric metric = KnnMetric::kEuclidean;  // k-NN distance
  double ridge = 1e-4;           // Mahalanobis covariance ridge
  int pca_dim = 64;              // PCA-KMeans components {32, 64, 128} (capped by data)
  int clusters = 32;             // PCA-KMeans k {16, 32, 64} (capped by data)
  int kmeans_iters = 100;        // Lloyd iterations
  std::uint64_t seed = 0;        // k-means++ seed
  ThresholdConfig threshold;     // default: FAIL-Detect band (as SAFE calibrates these)

  // Every problem.
  std::vector<std::string> problems() const;
};

// Which embedding detector.
enum class EmbeddingMethod { kKnn, kMahalanobis, kPcaKMeans };

// k-NN / Mahalanobis / PCA-KMeans behind FailureScorer.
class EmbeddingScorer : public FailureScorer {
 public:
  // An unfitted scorer (throws on an invalid config).
  EmbeddingScorer(EmbeddingMethod method, const EmbeddingScorerConfig& cfg);
  // The settings.
  const EmbeddingScorerConfig& settings() const { return cfg_; }
  // Raw distance of x (D,) to class S (failed = false) or F (failed = true).
  double distance(const float* x, bool failed) const;

  std::string method() const override;
  nlohmann::json config() const override;
  std::vector<std::string> required_streams() const override { return {cfg_.stream}; }
  void fit(const RolloutSet& set, const std::vector<std::size_t>& train) override;
  bool fitted() const override { return fitted_; }
  std::vector<double> step_scores(const RolloutFeatures& r) const override;

 protected:
  const ThresholdConfig& threshold_config() const override { return cfg_.threshold; }
  void save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const override;
  void load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) override;

 private:
  struct ClassModel {
    std::vector<float> rows;   // (N, D) kept features (k-NN)
    std::vector<double> rows_d;  // (N, D) the same in double, unit-normalised for cosine (batched path)
    std::vector<double> sq_norm; // (N,) squared norms of rows_d
    GaussianModel gauss;       // Mahalanobis
    PcaModel pca;              // PCA-KMeans
    std::vector<double> centroids;  // (k', pca.dim)
    bool present = false;
  };
  // Fills rows_d / sq_norm of the k-NN class models from rows.
  void prepare_knn();
  EmbeddingMethod kind_;
  EmbeddingScorerConfig cfg_;
  int dim_ = 0;
  ClassModel cls_[2];  // [0] successes, [1] failures
  bool fitted_ = false;
};

// JSON of the config (keys as the field names; metric "euclidean"|"cosine").
nlohmann::json to_json(const EmbeddingScorerConfig& c);
// Parses over `base`; throws listing unknown keys and bad values.
EmbeddingScorerConfig embedding_config_from_json(const nlohmann::json& j, EmbeddingScorerConfig base);

}  // namespace guard::baselines
