// k-NN, Mahalanobis and PCA-KMeans detectors on per-step embeddings (two-sided).
#include "guard/baselines/embedding_scorers.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>
#include <stdexcept>

#include "json_util.h"
#include "threshold_json.h"
#include "torch_util.h"

namespace guard::baselines {

namespace {

// Rounds to float precision (so saved and in-memory parameters are identical).
void round_float(std::vector<double>& v) {
  for (auto& x : v) x = static_cast<double>(static_cast<float>(x));
}

std::string metric_name(KnnMetric m) { return m == KnnMetric::kCosine ? "cosine" : "euclidean"; }

}  // namespace

double knn_mean_distance(const float* q, const std::vector<float>& refs, int dim, int k, KnnMetric metric) {
  const std::size_t n = refs.size() / static_cast<std::size_t>(dim);
  if (n == 0 || k < 1) throw std::invalid_argument("knn_mean_distance: needs >= 1 reference row and k >= 1");
  std::vector<double> d(n);
  double qn = 0.0;
  for (int j = 0; j < dim; ++j) qn += static_cast<double>(q[j]) * q[j];
  qn = std::max(std::sqrt(qn), 1e-12);
  for (std::size_t i = 0; i < n; ++i) {
    const float* r = refs.data() + i * static_cast<std::size_t>(dim);
    double acc = 0.0, rn = 0.0, dot = 0.0;
    for (int j = 0; j < dim; ++j) {
      const double diff = static_cast<double>(q[j]) - r[j];
      acc += diff * diff;
      rn += static_cast<double>(r[j]) * r[j];
      dot += static_cast<double>(q[j]) * r[j];
    }
    d[i] = metric == KnnMetric::kEuclidean ? std::sqrt(acc) : 1.0 - dot / (qn * std::max(std::sqrt(rn), 1e-12));
  }
  const std::size_t kk = std::min<std::size_t>(static_cast<std::size_t>(k), n);
  std::partial_sort(d.begin(), d.begin() + static_cast<std::ptrdiff_t>(kk), d.end());
  double s = 0.0;
  for (std::size_t i = 0; i < kk; ++i) s += d[i];
  return s / static_cast<double>(kk);
}

GaussianModel fit_gaussian(const std::vector<float>& rows, int dim, double ridge) {
  const int64_t n = static_cast<int64_t>(rows.size()) / dim;
  if (n < 1) throw std::invalid_argument("fit_gaussian: no rows");
  torch::NoGradGuard g;
  auto X = detail::rows_tensor(rows, n, dim).to(torch::kFloat64);
  auto mu = X.mean(0);
  auto Xc = X - mu;
  auto cov = Xc.t().mm(Xc) / static_cast<double>(n) + ridge * torch::eye(dim, torch::kFloat64);
  auto inv = torch::linalg::pinv(cov, 1e-15, /*hermitian=*/true).contiguous();
  GaussianModel m;
  m.mean.assign(mu.data_ptr<double>(), mu.data_ptr<double>() + dim);
  m.inv_cov.assign(inv.data_ptr<double>(), inv.data_ptr<double>() + static_cast<int64_t>(dim) * dim);
  return m;
}

double mahalanobis_distance(const GaussianModel& g, const float* x) {
  const std::size_t D = g.mean.size();
  std::vector<double> d(D);
  for (std::size_t i = 0; i < D; ++i) d[i] = static_cast<double>(x[i]) - g.mean[i];
  double acc = 0.0;
  for (std::size_t i = 0; i < D; ++i) {
    double row = 0.0;
    for (std::size_t j = 0; j < D; ++j) row += g.inv_cov[i * D + j] * d[j];
    acc += d[i] * row;
  }
  return std::sqrt(std::max(acc, 0.0));
}

std::vector<double> PcaModel::project(const float* x) const {
  const std::size_t D = mean.size();
  std::vector<double> z(static_cast<std::size_t>(dim), 0.0);
  for (int c = 0; c < dim; ++c) {
    double acc = 0.0;
    for (std::size_t j = 0; j < D; ++j) acc += components[static_cast<std::size_t>(c) * D + j] * (x[j] - mean[j]);
    z[static_cast<std::size_t>(c)] = acc;
  }
  return z;
}

std::vector<double> PcaModel::reconstruct(const float* x) const {
  const std::size_t D = mean.size();
  const auto z = project(x);
  std::vector<double> r = mean;
  for (int c = 0; c < dim; ++c)
    for (std::size_t j = 0; j < D; ++j) r[j] += components[static_cast<std::size_t>(c) * D + j] * z[static_cast<std::size_t>(c)];
  return r;
}

PcaModel fit_pca(const std::vector<float>& rows, int D, int dim) {
  const int64_t n = static_cast<int64_t>(rows.size()) / D;
  if (n < 1 || dim < 1) throw std::invalid_argument("fit_pca: needs rows and dim >= 1");
  torch::NoGradGuard g;
  auto X = detail::rows_tensor(rows, n, D).to(torch::kFloat64);
  auto mu = X.mean(0);
  auto Xc = X - mu;
  auto cov = Xc.t().mm(Xc) / static_cast<double>(std::max<int64_t>(n - 1, 1));
  auto [evals, evecs] = torch::linalg::eigh(cov, "L");  // ascending
  PcaModel m;
  m.dim = static_cast<int>(std::min<int64_t>({static_cast<int64_t>(dim), static_cast<int64_t>(D), n}));
  m.mean.assign(mu.data_ptr<double>(), mu.data_ptr<double>() + D);
  auto top = evecs.flip({1}).narrow(1, 0, m.dim).t().contiguous();  // (dim, D), descending variance
  // fix each direction's sign (largest |entry| positive) so the basis is deterministic
  for (int c = 0; c < m.dim; ++c) {
    auto row = top[c];
    const auto idx = row.abs().argmax().item<int64_t>();
    if (row[idx].item<double>() < 0) top[c].mul_(-1.0);
  }
  auto ev = evals.flip({0}).narrow(0, 0, m.dim).contiguous();
  m.components.assign(top.data_ptr<double>(), top.data_ptr<double>() + static_cast<int64_t>(m.dim) * D);
  m.variances.assign(ev.data_ptr<double>(), ev.data_ptr<double>() + m.dim);
  return m;
}

std::vector<double> kmeans(const std::vector<double>& rows, int d, int k, int max_iter, std::uint64_t seed) {
  const std::size_t n = rows.size() / static_cast<std::size_t>(d);
  if (n == 0 || k < 1) throw std::invalid_argument("kmeans: needs rows and k >= 1");
  const std::size_t K = std::min<std::size_t>(static_cast<std::size_t>(k), n);
  std::mt19937_64 gen(seed);
  auto dist2 = [&](const double* a, const double* b) {
    double s = 0.0;
    for (int j = 0; j < d; ++j) s += (a[j] - b[j]) * (a[j] - b[j]);
    return s;
  };
  // k-means++ seeding
  std::vector<double> C;
  C.reserve(K * static_cast<std::size_t>(d));
  std::uniform_int_distribution<std::size_t> pick(0, n - 1);
  std::size_t first = pick(gen);
  C.insert(C.end(), rows.begin() + static_cast<std::ptrdiff_t>(first * d), rows.begin() + static_cast<std::ptrdiff_t>((first + 1) * d));
  std::vector<double> best(n, std::numeric_limits<double>::infinity());
  while (C.size() / static_cast<std::size_t>(d) < K) {
    const double* last = C.data() + C.size() - static_cast<std::size_t>(d);
    double total = 0.0;
    for (std::size_t i = 0; i < n; ++i) {
      best[i] = std::min(best[i], dist2(rows.data() + i * d, last));
      total += best[i];
    }
    std::size_t next = 0;
    if (total <= 0.0) {
      next = pick(gen);  // all points coincide with centroids: any point
    } else {
      std::uniform_real_distribution<double> u(0.0, total);
      double r = u(gen), acc = 0.0;
      for (std::size_t i = 0; i < n; ++i) {
        acc += best[i];
        if (acc >= r) {
          next = i;
          break;
        }
        next = i;
      }
    }
    C.insert(C.end(), rows.begin() + static_cast<std::ptrdiff_t>(next * d), rows.begin() + static_cast<std::ptrdiff_t>((next + 1) * d));
  }
  // Lloyd iterations
  std::vector<std::size_t> assign(n, K);
  for (int it = 0; it < max_iter; ++it) {
    bool changed = false;
    for (std::size_t i = 0; i < n; ++i) {
      std::size_t bi = 0;
      double bd = std::numeric_limits<double>::infinity();
      for (std::size_t c = 0; c < K; ++c) {
        const double dd = dist2(rows.data() + i * d, C.data() + c * d);
        if (dd < bd) {
          bd = dd;
          bi = c;
        }
      }
      if (assign[i] != bi) {
        assign[i] = bi;
        changed = true;
      }
    }
    if (!changed) break;
    std::vector<double> sum(K * static_cast<std::size_t>(d), 0.0);
    std::vector<std::size_t> cnt(K, 0);
    for (std::size_t i = 0; i < n; ++i) {
      ++cnt[assign[i]];
      for (int j = 0; j < d; ++j) sum[assign[i] * d + j] += rows[i * d + j];
    }
    for (std::size_t c = 0; c < K; ++c)
      if (cnt[c] > 0)  // an empty cluster keeps its centroid
        for (int j = 0; j < d; ++j) C[c * d + j] = sum[c * d + j] / static_cast<double>(cnt[c]);
  }
  return C;
}

std::vector<std::string> EmbeddingScorerConfig::problems() const {
  std::vector<std::string> p = threshold.problems();
  if (stream.empty()) p.push_back("stream must be named");
  if (k < 1) p.push_back("k must be >= 1, got " + std::to_string(k));
  if (!(ridge >= 0.0)) p.push_back("ridge must be >= 0");
  if (pca_dim < 1) p.push_back("pca_dim must be >= 1, got " + std::to_string(pca_dim));
  if (clusters < 1) p.push_back("clusters must be >= 1, got " + std::to_string(clusters));
  if (kmeans_iters < 1) p.push_back("kmeans_iters must be >= 1");
  if (threshold.rule == ThresholdRule::kMethod) p.push_back("threshold rule \"method\" is not available here");
  return p;
}

nlohmann::json to_json(const EmbeddingScorerConfig& c) {
  return {{"stream", c.stream},   {"two_sided", c.two_sided}, {"cumulative", c.cumulative},
          {"k", c.k},             {"metric", metric_name(c.metric)}, {"ridge", c.ridge},
          {"pca_dim", c.pca_dim}, {"clusters", c.clusters}, {"kmeans_iters", c.kmeans_iters},
          {"seed", c.seed},       {"threshold", to_json(c.threshold)}};
}

EmbeddingScorerConfig embedding_config_from_json(const nlohmann::json& j, EmbeddingScorerConfig c) {
  detail::JsonReader rd(j, "embedding scorer");
  std::string metric = metric_name(c.metric);
  rd.get("stream", c.stream);
  rd.get("two_sided", c.two_sided);
  rd.get("cumulative", c.cumulative);
  rd.get("k", c.k);
  rd.get("metric", metric);
  rd.get("ridge", c.ridge);
  rd.get("pca_dim", c.pca_dim);
  rd.get("clusters", c.clusters);
  rd.get("kmeans_iters", c.kmeans_iters);
  rd.get("seed", c.seed);
  std::vector<std::string> extra;
  detail::read_threshold(rd, c.threshold, extra);
  if (metric == "cosine") c.metric = KnnMetric::kCosine;
  else if (metric == "euclidean") c.metric = KnnMetric::kEuclidean;
  else extra.push_back("\"metric\": expected euclidean | cosine, got \"" + metric + "\"");
  for (auto& p : c.problems()) extra.push_back(p);
  rd.finish(extra);
  return c;
}

EmbeddingScorer::EmbeddingScorer(EmbeddingMethod method, const EmbeddingScorerConfig& cfg) : kind_(method), cfg_(cfg) {
  detail::throw_problems(this->method(), cfg_.problems());
}

std::string EmbeddingScorer::method() const {
  switch (kind_) {
    case EmbeddingMethod::kKnn: return cfg_.metric == KnnMetric::kCosine ? "knn_cosine" : "knn_euclidean";
    case EmbeddingMethod::kMahalanobis: return "mahalanobis";
    case EmbeddingMethod::kPcaKMeans: return "pca_kmeans";
  }
  return "knn_euclidean";
}

nlohmann::json EmbeddingScorer::config() const {
  auto j = to_json(cfg_);
  // only the keys that matter for this method
  if (kind_ != EmbeddingMethod::kKnn) j.erase("k");
  if (kind_ != EmbeddingMethod::kMahalanobis) j.erase("ridge");
  if (kind_ != EmbeddingMethod::kPcaKMeans) {
    j.erase("pca_dim");
    j.erase("clusters");
    j.erase("kmeans_iters");
    j.erase("seed");
  }
  if (kind_ != EmbeddingMethod::kKnn) j.erase("metric");
  return j;
}

void EmbeddingScorer::fit(const RolloutSet& set, const std::vector<std::size_t>& train) {
  require_streams(set, train, {cfg_.stream}, method());
  reset_calibration();
  fitted_ = false;
  const auto& shape = set.rollouts[train.front()].stream(cfg_.stream).step_shape;
  if (shape.size() != 1) throw std::invalid_argument(method() + ": stream \"" + cfg_.stream + "\" must be (T, D)");
  dim_ = static_cast<int>(shape[0]);
  for (auto& c : cls_) c = ClassModel();
  for (auto i : train) {
    const auto& r = set.rollouts[i];
    const auto& s = r.stream(cfg_.stream);
    auto& rows = cls_[r.failed ? 1 : 0].rows;
    rows.insert(rows.end(), s.data.begin(), s.data.end());
  }
  for (int c = 0; c < 2; ++c) {
    auto& m = cls_[c];
    m.present = !m.rows.empty();
    if (!m.present) {
      if (c == 0 || cfg_.two_sided)
        throw std::invalid_argument(method() + ": the training split has no " +
                                    std::string(c == 0 ? "successful" : "failed") + " steps (two_sided needs both)");
      continue;
    }
    if (kind_ == EmbeddingMethod::kMahalanobis) {
      m.gauss = fit_gaussian(m.rows, dim_, cfg_.ridge);
      round_float(m.gauss.mean);
      round_float(m.gauss.inv_cov);
      m.rows.clear();
    } else if (kind_ == EmbeddingMethod::kPcaKMeans) {
      m.pca = fit_pca(m.rows, dim_, cfg_.pca_dim);
      round_float(m.pca.mean);
      round_float(m.pca.components);
      const std::size_t n = m.rows.size() / static_cast<std::size_t>(dim_);
      std::vector<double> z;
      z.reserve(n * static_cast<std::size_t>(m.pca.dim));
      for (std::size_t i = 0; i < n; ++i) {
        auto p = m.pca.project(m.rows.data() + i * static_cast<std::size_t>(dim_));
        z.insert(z.end(), p.begin(), p.end());
      }
      m.centroids = kmeans(z, m.pca.dim, cfg_.clusters, cfg_.kmeans_iters, cfg_.seed + static_cast<std::uint64_t>(c));
      round_float(m.centroids);
      m.rows.clear();
    }
  }
  if (kind_ == EmbeddingMethod::kKnn) prepare_knn();
  fitted_ = true;
}

void EmbeddingScorer::prepare_knn() {
  for (auto& m : cls_) {
    const std::size_t D = static_cast<std::size_t>(dim_), n = m.rows.size() / D;
    m.rows_d.assign(m.rows.begin(), m.rows.end());
    m.sq_norm.assign(n, 0.0);
    for (std::size_t i = 0; i < n; ++i) {
      double s2 = 0.0;
      for (std::size_t j = 0; j < D; ++j) s2 += m.rows_d[i * D + j] * m.rows_d[i * D + j];
      if (cfg_.metric == KnnMetric::kCosine) {
        const double nrm = std::max(std::sqrt(s2), 1e-12);
        for (std::size_t j = 0; j < D; ++j) m.rows_d[i * D + j] /= nrm;
      }
      m.sq_norm[i] = s2;
    }
  }
}

double EmbeddingScorer::distance(const float* x, bool failed) const {
  if (!fitted_) throw std::logic_error(method() + ": distance() before fit()");
  const auto& m = cls_[failed ? 1 : 0];
  if (!m.present) throw std::logic_error(method() + ": no " + std::string(failed ? "failure" : "success") + " model");
  switch (kind_) {
    case EmbeddingMethod::kKnn: return knn_mean_distance(x, m.rows, dim_, cfg_.k, cfg_.metric);
    case EmbeddingMethod::kMahalanobis: return mahalanobis_distance(m.gauss, x);
    case EmbeddingMethod::kPcaKMeans: {
      const auto z = m.pca.project(x);
      const std::size_t d = static_cast<std::size_t>(m.pca.dim);
      double best = std::numeric_limits<double>::infinity();
      for (std::size_t c = 0; c * d < m.centroids.size(); ++c) {
        double s = 0.0;
        for (std::size_t j = 0; j < d; ++j) s += (z[j] - m.centroids[c * d + j]) * (z[j] - m.centroids[c * d + j]);
        best = std::min(best, s);
      }
      return std::sqrt(best);
    }
  }
  return 0.0;
}

namespace {

// Batched k-NN (T queries vs N rows, rows prepared in double): mean of the k smallest distances.
std::vector<double> knn_batch(const std::vector<float>& queries, const std::vector<double>& rows_d,
                              const std::vector<double>& sq_norm, int D, int k, KnnMetric metric) {
  torch::NoGradGuard g;
  const int64_t T = static_cast<int64_t>(queries.size()) / D, N = static_cast<int64_t>(sq_norm.size());
  auto Q = torch::from_blob(const_cast<float*>(queries.data()), {T, D}, torch::kFloat32).to(torch::kFloat64);
  auto R = torch::from_blob(const_cast<double*>(rows_d.data()), {N, D}, torch::kFloat64);
  torch::Tensor dist;  // (T, N)
  if (metric == KnnMetric::kEuclidean) {
    auto r2 = torch::from_blob(const_cast<double*>(sq_norm.data()), {1, N}, torch::kFloat64);
    dist = ((Q * Q).sum(1, true) + r2 - 2.0 * Q.mm(R.t())).clamp_min(0.0).sqrt();
  } else {
    dist = 1.0 - (Q / Q.norm(2, 1, true).clamp_min(1e-12)).mm(R.t());
  }
  const int64_t kk = std::min<int64_t>(k, N);
  auto top = std::get<0>(dist.topk(kk, 1, /*largest=*/false)).mean(1).contiguous();
  return std::vector<double>(top.data_ptr<double>(), top.data_ptr<double>() + T);
}

torch::Tensor dtensor(const std::vector<double>& v, std::vector<int64_t> shape) {
  return torch::from_blob(const_cast<double*>(v.data()), shape, torch::kFloat64);
}

std::vector<double> to_vec(const torch::Tensor& t0) {
  auto t = t0.contiguous();
  return std::vector<double>(t.data_ptr<double>(), t.data_ptr<double>() + t.numel());
}

std::vector<double> mahalanobis_batch(const std::vector<float>& x, const GaussianModel& g, int D) {
  torch::NoGradGuard ng;
  const int64_t T = static_cast<int64_t>(x.size()) / D;
  auto X = torch::from_blob(const_cast<float*>(x.data()), {T, D}, torch::kFloat32).to(torch::kFloat64);
  auto d = X - dtensor(g.mean, {D});
  return to_vec((d.mm(dtensor(g.inv_cov, {D, D})) * d).sum(1).clamp_min(0.0).sqrt());
}

std::vector<double> pca_kmeans_batch(const std::vector<float>& x, const PcaModel& p, const std::vector<double>& C, int D) {
  torch::NoGradGuard ng;
  const int64_t T = static_cast<int64_t>(x.size()) / D, d = p.dim, K = static_cast<int64_t>(C.size()) / p.dim;
  auto X = torch::from_blob(const_cast<float*>(x.data()), {T, D}, torch::kFloat32).to(torch::kFloat64);
  auto Z = (X - dtensor(p.mean, {D})).mm(dtensor(p.components, {d, D}).t());  // (T, d)
  auto Cm = dtensor(C, {K, d});
  auto d2 = ((Z * Z).sum(1, true) + (Cm * Cm).sum(1).unsqueeze(0) - 2.0 * Z.mm(Cm.t())).clamp_min(0.0);  // (T, K)
  return to_vec(std::get<0>(d2.min(1)).sqrt());
}

}  // namespace

std::vector<double> EmbeddingScorer::step_scores(const RolloutFeatures& r) const {
  if (!fitted_) throw std::logic_error(method() + ": step_scores() before fit()");
  const auto& s = r.stream(cfg_.stream);
  if (s.step_shape.size() != 1 || s.step_shape[0] != dim_)
    throw std::invalid_argument(method() + ": rollout " + r.id + ": stream \"" + cfg_.stream + "\" must be (T, " +
                                std::to_string(dim_) + ")");
  const std::size_t T = s.length();
  std::vector<double> out(T, 0.0);
  if (T == 0) return out;
  for (int c = 0; c < (cfg_.two_sided ? 2 : 1); ++c) {
    std::vector<double> d(T);
    // batched paths (row t uses only step t); distance() is the per-step reference
    if (kind_ == EmbeddingMethod::kKnn) d = knn_batch(s.data, cls_[c].rows_d, cls_[c].sq_norm, dim_, cfg_.k, cfg_.metric);
    else if (kind_ == EmbeddingMethod::kMahalanobis) d = mahalanobis_batch(s.data, cls_[c].gauss, dim_);
    else d = pca_kmeans_batch(s.data, cls_[c].pca, cls_[c].centroids, dim_);
    for (std::size_t t = 0; t < T; ++t) out[t] += c == 0 ? d[t] : -d[t];
  }
  return aggregate(out, cfg_.cumulative ? Aggregation::kCumsum : Aggregation::kRaw);
}

void EmbeddingScorer::save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const {
  state["dim"] = dim_;
  for (int c = 0; c < 2; ++c) {
    const auto& m = cls_[c];
    const std::string p = c == 0 ? "success" : "failure";
    state[p + "_present"] = m.present;
    if (!m.present) continue;
    const int64_t D = dim_;
    if (kind_ == EmbeddingMethod::kKnn) {
      arrays[p + ".rows"] = detail::st_tensor(m.rows, {static_cast<int64_t>(m.rows.size()) / D, D});
    } else if (kind_ == EmbeddingMethod::kMahalanobis) {
      arrays[p + ".mean"] = detail::st_tensor_d(m.gauss.mean, {D});
      arrays[p + ".inv_cov"] = detail::st_tensor_d(m.gauss.inv_cov, {D, D});
    } else {
      const int64_t d = m.pca.dim;
      arrays[p + ".pca_mean"] = detail::st_tensor_d(m.pca.mean, {D});
      arrays[p + ".pca_components"] = detail::st_tensor_d(m.pca.components, {d, D});
      arrays[p + ".pca_variances"] = detail::st_tensor_d(m.pca.variances, {d});
      arrays[p + ".centroids"] = detail::st_tensor_d(m.centroids, {static_cast<int64_t>(m.centroids.size()) / d, d});
    }
  }
}

void EmbeddingScorer::load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) {
  dim_ = state.at("dim").get<int>();
  for (int c = 0; c < 2; ++c) {
    auto& m = cls_[c];
    m = ClassModel();
    const std::string p = c == 0 ? "success" : "failure";
    m.present = state.at(p + "_present").get<bool>();
    if (!m.present) continue;
    if (kind_ == EmbeddingMethod::kKnn) {
      m.rows = detail::st_get(arrays, p + ".rows", where).data;
    } else if (kind_ == EmbeddingMethod::kMahalanobis) {
      m.gauss.mean = detail::st_doubles(detail::st_get(arrays, p + ".mean", where));
      m.gauss.inv_cov = detail::st_doubles(detail::st_get(arrays, p + ".inv_cov", where));
    } else {
      const auto& comp = detail::st_get(arrays, p + ".pca_components", where);
      m.pca.dim = static_cast<int>(comp.shape.at(0));
      m.pca.mean = detail::st_doubles(detail::st_get(arrays, p + ".pca_mean", where));
      m.pca.components = detail::st_doubles(comp);
      m.pca.variances = detail::st_doubles(detail::st_get(arrays, p + ".pca_variances", where));
      m.centroids = detail::st_doubles(detail::st_get(arrays, p + ".centroids", where));
    }
  }
  if (kind_ == EmbeddingMethod::kKnn) prepare_knn();
  fitted_ = true;
}

}  // namespace guard::baselines
