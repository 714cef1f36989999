// GRU / LSTM / Transformer window classifiers.
#include "guard/core/problems.h"
#include "guard/detect/classifier.h"

#include <cmath>
#include <limits>
#include <mutex>
#include <sstream>
#include <stdexcept>

#include "classifier_net.h"

namespace guard {

std::vector<std::string> ClassifierConfig::problems() const {
  std::vector<std::string> out;
  if (n_features < 1) out.push_back("classifier: n_features must be >= 1, got " + std::to_string(n_features));
  if (hidden < 1) out.push_back("classifier: hidden must be >= 1, got " + std::to_string(hidden));
  if (layers < 1 || layers > 8) out.push_back("classifier: layers must be in [1, 8], got " + std::to_string(layers));
  if (!(dropout >= 0.0 && dropout < 1.0))
    out.push_back("classifier: dropout must be in [0, 1), got " + std::to_string(dropout));
  if (type == ClassifierType::kTransformer) {
    if (heads < 1 || (hidden > 0 && hidden % heads != 0))
      out.push_back("classifier: heads (" + std::to_string(heads) + ") must be >= 1 and divide hidden (" +
                    std::to_string(hidden) + ")");
    if (ff_dim < 1) out.push_back("classifier: ff_dim must be >= 1, got " + std::to_string(ff_dim));
    if (max_len < 1) out.push_back("classifier: max_len must be >= 1, got " + std::to_string(max_len));
  }
  return out;
}

void ClassifierConfig::validate() const { throw_if_problems(problems()); }

ClassifierType parse_classifier_type(const std::string& name) {
  if (name == "gru") return ClassifierType::kGRU;
  if (name == "lstm") return ClassifierType::kLSTM;
  if (name == "transformer") return ClassifierType::kTransformer;
  throw std::invalid_argument("classifier type: expected gru, lstm or transformer, got '" + name + "'");
}

std::string to_string(ClassifierType type) {
  switch (type) {
    case ClassifierType::kGRU: return "gru";
    case ClassifierType::kLSTM: return "lstm";
    case ClassifierType::kTransformer: return "transformer";
  }
  return "?";
}

PositionalEncoding parse_positional_encoding(const std::string& name) {
  if (name == "sinusoidal") return PositionalEncoding::kSinusoidal;
  if (name == "learned") return PositionalEncoding::kLearned;
  if (name == "none") return PositionalEncoding::kNone;
  throw std::invalid_argument("positional encoding: expected sinusoidal, learned or none, got '" + name + "'");
}

std::string to_string(PositionalEncoding pe) {
  switch (pe) {
    case PositionalEncoding::kSinusoidal: return "sinusoidal";
    case PositionalEncoding::kLearned: return "learned";
    case PositionalEncoding::kNone: return "none";
  }
  return "?";
}

namespace detail {

torch::Tensor dropout(const torch::Tensor& x, double p, bool training, at::Generator* gen) {
  if (!training || p <= 0.0) return x;
  TORCH_CHECK(gen != nullptr, "classifier: dropout in training mode needs the net's generator (seed_dropout)");
  auto keep = torch::empty_like(x).bernoulli_(1.0 - p, *gen);
  return x * keep * (1.0 / (1.0 - p));
}

EncoderLayerImpl::EncoderLayerImpl(int d_model, int h, int ff_dim, double dropout_p) : heads(h), p(dropout_p) {
  in_proj = register_module("in_proj", torch::nn::Linear(d_model, 3 * d_model));
  out_proj = register_module("out_proj", torch::nn::Linear(d_model, d_model));
  linear1 = register_module("linear1", torch::nn::Linear(d_model, ff_dim));
  linear2 = register_module("linear2", torch::nn::Linear(ff_dim, d_model));
  norm1 = register_module("norm1", torch::nn::LayerNorm(torch::nn::LayerNormOptions({d_model})));
  norm2 = register_module("norm2", torch::nn::LayerNorm(torch::nn::LayerNormOptions({d_model})));
  // PyTorch's MultiheadAttention: Xavier-uniform input projection, zero biases
  torch::NoGradGuard no_grad;
  torch::nn::init::xavier_uniform_(in_proj->weight);
  in_proj->bias.zero_();
  out_proj->bias.zero_();
}

torch::Tensor EncoderLayerImpl::forward(const torch::Tensor& x, const torch::Tensor& pad, at::Generator* gen) {
  const int64_t B = x.size(0), L = x.size(1), d = x.size(2), dh = d / heads;
  const bool tr = is_training();
  auto qkv = in_proj->forward(x).view({B, L, 3, heads, dh}).permute({2, 0, 3, 1, 4});  // (3, B, heads, L, dh)
  auto scores = torch::matmul(qkv[0], qkv[1].transpose(-2, -1)) * (1.0 / std::sqrt(static_cast<double>(dh)));
  if (pad.defined()) scores = scores.masked_fill(pad.view({B, 1, 1, L}), std::numeric_limits<float>::lowest());
  auto att = dropout(torch::softmax(scores, -1), p, tr, gen);
  auto o = torch::matmul(att, qkv[2]).transpose(1, 2).reshape({B, L, d});
  auto y = norm1->forward(x + dropout(out_proj->forward(o), p, tr, gen));
  auto f = linear2->forward(dropout(torch::relu(linear1->forward(y)), p, tr, gen));
  return norm2->forward(y + dropout(f, p, tr, gen));
}

ClassifierNetImpl::ClassifierNetImpl(const ClassifierConfig& c) : cfg(c) {
  switch (cfg.type) {
    case ClassifierType::kGRU:
      for (int l = 0; l < cfg.layers; ++l)
        gru.push_back(register_module("gru" + std::to_string(l),
                                      torch::nn::GRU(torch::nn::GRUOptions(l == 0 ? cfg.n_features : cfg.hidden, cfg.hidden)
                                                         .batch_first(true))));
      break;
    case ClassifierType::kLSTM:
      for (int l = 0; l < cfg.layers; ++l)
        lstm.push_back(register_module("lstm" + std::to_string(l),
                                       torch::nn::LSTM(torch::nn::LSTMOptions(l == 0 ? cfg.n_features : cfg.hidden, cfg.hidden)
                                                           .batch_first(true))));
      break;
    case ClassifierType::kTransformer: {
      input_proj = register_module("input_proj", torch::nn::Linear(cfg.n_features, cfg.hidden));
      for (int l = 0; l < cfg.layers; ++l)
        encoder.push_back(register_module("encoder" + std::to_string(l),
                                          EncoderLayer(cfg.hidden, cfg.heads, cfg.ff_dim, cfg.dropout)));
      if (cfg.positional == PositionalEncoding::kSinusoidal) {
        // PE(pos, 2i) = sin(pos / 10000^(2i/d)), PE(pos, 2i+1) = cos(...)
        auto pe = torch::zeros({cfg.max_len, cfg.hidden});
        auto acc = pe.accessor<float, 2>();
        for (int p = 0; p < cfg.max_len; ++p)
          for (int i = 0; i < cfg.hidden; ++i) {
            const double rate = std::pow(10000.0, -static_cast<double>(2 * (i / 2)) / cfg.hidden);
            acc[p][i] = static_cast<float>(i % 2 == 0 ? std::sin(p * rate) : std::cos(p * rate));
          }
        pos_table = register_buffer("pos_table", pe);
      } else if (cfg.positional == PositionalEncoding::kLearned) {
        pos_table = register_parameter("pos_table", torch::randn({cfg.max_len, cfg.hidden}) * 0.02);
      }
      break;
    }
  }
  head = register_module("head", torch::nn::Linear(cfg.hidden, 1));
}

void ClassifierNetImpl::seed_dropout(std::uint64_t seed) { gen = at::detail::createCPUGenerator(seed); }

torch::Tensor ClassifierNetImpl::forward(const torch::Tensor& x, const torch::Tensor& valid) {
  TORCH_CHECK(x.dim() == 3 && x.size(2) == cfg.n_features, "classifier: input must be (B, L, ", cfg.n_features,
              "), got ", x.sizes());
  at::Generator* g = gen ? &*gen : nullptr;
  const bool tr = is_training();
  torch::Tensor h = x;  // (B, L, hidden) after the backbone
  switch (cfg.type) {
    case ClassifierType::kGRU:
      for (std::size_t l = 0; l < gru.size(); ++l) {
        if (l > 0) h = dropout(h, cfg.dropout, tr, g);  // between layers, as a multi-layer GRU
        h = std::get<0>(gru[l]->forward(h));
      }
      break;
    case ClassifierType::kLSTM:
      for (std::size_t l = 0; l < lstm.size(); ++l) {
        if (l > 0) h = dropout(h, cfg.dropout, tr, g);
        h = std::get<0>(lstm[l]->forward(h));
      }
      break;
    case ClassifierType::kTransformer: {
      const int64_t L = x.size(1);
      TORCH_CHECK(L <= cfg.max_len, "classifier: window of ", L, " steps exceeds max_len ", cfg.max_len);
      h = input_proj->forward(x);
      if (pos_table.defined()) h = h + pos_table.slice(0, 0, L).unsqueeze(0);
      torch::Tensor pad;  // (B, L) true on padding
      if (valid.defined() && !valid.all().item<bool>()) pad = valid.logical_not();
      for (auto& layer : encoder) h = layer->forward(h, pad, g);
      break;
    }
  }
  return head->forward(dropout(h, cfg.dropout, tr, g)).squeeze(-1);
}

}  // namespace detail

Classifier::Classifier(const ClassifierConfig& cfg, uint64_t seed) : cfg_(cfg) {
  cfg.validate();
  // libtorch initialisers draw from the default generator: seeded for this construction under
  // the process-wide lock (constructions in other threads cannot interleave), then restored.
  ScopedGlobalSeed seeded(seed);
  net_ = std::make_shared<detail::ClassifierNetBox>(detail::ClassifierNetBox{detail::ClassifierNet(cfg)});
  net_->net->eval();
}

at::Tensor Classifier::logits(const at::Tensor& x, const at::Tensor& valid) const {
  return net_->net->forward(x, valid);
}

at::Tensor Classifier::probabilities(const at::Tensor& x, const at::Tensor& valid) const {
  torch::NoGradGuard no_grad;
  return torch::sigmoid(net_->net->forward(x, valid));
}

void Classifier::window_probabilities(const float* x, std::size_t len, float* p_out) const {
  torch::NoGradGuard no_grad;
  auto xt = torch::from_blob(const_cast<float*>(x), {1, static_cast<int64_t>(len), cfg_.n_features}, torch::kFloat32);
  auto p = torch::sigmoid(net_->net->forward(xt, torch::Tensor())).contiguous();  // (1, len)
  const float* src = p.data_ptr<float>();
  std::copy(src, src + len, p_out);
}

std::mutex& global_generator_mutex() {
  static std::mutex m;
  return m;
}

ScopedGlobalSeed::ScopedGlobalSeed(std::uint64_t seed) : lock_(global_generator_mutex()) {
  saved_ = at::detail::getDefaultCPUGenerator().get_state();
  torch::manual_seed(seed);
}

ScopedGlobalSeed::~ScopedGlobalSeed() {
  auto gen = at::detail::getDefaultCPUGenerator();
  gen.set_state(saved_);
}

void Classifier::set_training(bool on) { net_->net->train(on); }

void Classifier::seed_dropout(std::uint64_t seed) { net_->net->seed_dropout(seed); }

bool Classifier::training() const { return net_->net->is_training(); }

std::vector<std::pair<std::string, at::Tensor>> Classifier::named_tensors() const {
  std::vector<std::pair<std::string, at::Tensor>> out;
  for (const auto& kv : net_->net->named_parameters(true)) out.emplace_back(kv.key(), kv.value());
  for (const auto& kv : net_->net->named_buffers(true)) out.emplace_back(kv.key(), kv.value());
  return out;
}

std::vector<at::Tensor> Classifier::parameters() const { return net_->net->parameters(true); }

void Classifier::load_tensors(const std::vector<std::pair<std::string, at::Tensor>>& tensors) {
  torch::NoGradGuard no_grad;
  auto mine = named_tensors();
  if (tensors.size() != mine.size())
    throw std::invalid_argument("classifier load: expected " + std::to_string(mine.size()) + " tensors, got " +
                                std::to_string(tensors.size()));
  for (auto& [name, dst] : mine) {
    const at::Tensor* src = nullptr;
    for (const auto& [n2, t2] : tensors)
      if (n2 == name) src = &t2;
    if (!src) throw std::invalid_argument("classifier load: tensor '" + name + "' missing");
    if (src->sizes() != dst.sizes()) {
      std::ostringstream s;
      s << "classifier load: tensor '" << name << "': expected shape " << dst.sizes() << ", got " << src->sizes();
      throw std::invalid_argument(s.str());
    }
    dst.copy_(src->to(dst.scalar_type()));
  }
}

Classifier Classifier::clone() const {
  Classifier c(cfg_, 0);
  std::vector<std::pair<std::string, at::Tensor>> copies;
  for (const auto& [name, t] : named_tensors()) copies.emplace_back(name, t.detach().clone());
  c.load_tensors(copies);
  c.net_->net->train(net_->net->is_training());
  return c;
}

}  // namespace guard
