// GRU / LSTM / Transformer window classifiers.
#include "guard/core/problems.h"
#include "guard/detect/classifier.h"

#include <cmath>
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

ClassifierNetImpl::ClassifierNetImpl(const ClassifierConfig& c) : cfg(c) {
  const double inner_dropout = cfg.layers > 1 ? cfg.dropout : 0.0;
  switch (cfg.type) {
    case ClassifierType::kGRU:
      gru = register_module("gru", torch::nn::GRU(torch::nn::GRUOptions(cfg.n_features, cfg.hidden)
                                                      .num_layers(cfg.layers)
                                                      .batch_first(true)
                                                      .dropout(inner_dropout)));
      break;
    case ClassifierType::kLSTM:
      lstm = register_module("lstm", torch::nn::LSTM(torch::nn::LSTMOptions(cfg.n_features, cfg.hidden)
                                                         .num_layers(cfg.layers)
                                                         .batch_first(true)
                                                         .dropout(inner_dropout)));
      break;
    case ClassifierType::kTransformer: {
      input_proj = register_module("input_proj", torch::nn::Linear(cfg.n_features, cfg.hidden));
      torch::nn::TransformerEncoderLayerOptions lo(cfg.hidden, cfg.heads);
      lo.dim_feedforward(cfg.ff_dim).dropout(cfg.dropout);
      encoder = register_module(
          "encoder", torch::nn::TransformerEncoder(torch::nn::TransformerEncoderOptions(lo, cfg.layers)));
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
  drop = register_module("drop", torch::nn::Dropout(cfg.dropout));
  head = register_module("head", torch::nn::Linear(cfg.hidden, 1));
}

torch::Tensor ClassifierNetImpl::forward(const torch::Tensor& x, const torch::Tensor& valid) {
  TORCH_CHECK(x.dim() == 3 && x.size(2) == cfg.n_features, "classifier: input must be (B, L, ", cfg.n_features,
              "), got ", x.sizes());
  torch::Tensor h;  // (B, L, hidden)
  switch (cfg.type) {
    case ClassifierType::kGRU:
      h = std::get<0>(gru->forward(x));
      break;
    case ClassifierType::kLSTM:
      h = std::get<0>(lstm->forward(x));
      break;
    case ClassifierType::kTransformer: {
      const int64_t L = x.size(1);
      TORCH_CHECK(L <= cfg.max_len, "classifier: window of ", L, " steps exceeds max_len ", cfg.max_len);
      h = input_proj->forward(x);
      if (pos_table.defined()) h = h + pos_table.slice(0, 0, L).unsqueeze(0);
      h = h.transpose(0, 1);  // (L, B, hidden): 1.13's encoder is sequence-first
      torch::Tensor pad;      // (B, L) true on padding
      if (valid.defined() && !valid.all().item<bool>()) pad = valid.logical_not();
      h = encoder->forward(h, torch::Tensor(), pad).transpose(0, 1);
      break;
    }
  }
  return head->forward(drop->forward(h)).squeeze(-1);
}

}  // namespace detail

Classifier::Classifier(const ClassifierConfig& cfg, uint64_t seed) : cfg_(cfg) {
  cfg.validate();
  // libtorch initialisers draw from the default generator: seed it for this construction
  // and restore its previous state afterwards.
  auto gen = at::detail::getDefaultCPUGenerator();
  const auto saved = gen.get_state();
  torch::manual_seed(seed);
  net_ = std::make_shared<detail::ClassifierNetBox>(detail::ClassifierNetBox{detail::ClassifierNet(cfg)});
  gen.set_state(saved);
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

void Classifier::set_training(bool on) { net_->net->train(on); }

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
