// Temporal failure classifiers over windows of per-step features (paper section
// 3.6): GRU, LSTM or Transformer encoder with a per-timestep sigmoid output p_t.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <utility>
#include <vector>

namespace guard {

// Backbone of the classifier.
enum class ClassifierType { kGRU, kLSTM, kTransformer };

// Positional encoding of the Transformer (ignored by the recurrent models).
enum class PositionalEncoding { kSinusoidal, kLearned, kNone };

// Architecture. Defaults: GRU, hidden 64, 1 layer, dropout 0.2 (Pi0/SmolVLA-LIBERO choices).
struct ClassifierConfig {
  ClassifierType type = ClassifierType::kGRU;  // backbone
  int n_features = 7;                          // F: input features per step
  int hidden = 64;                             // hidden width / d_model (paper 32-128)
  int layers = 1;                              // recurrent or encoder layers (1-3)
  double dropout = 0.2;                        // dropout in [0, 1): between layers and before the head
  int heads = 4;                               // Transformer attention heads (must divide hidden)
  int ff_dim = 128;                            // Transformer feed-forward width
  PositionalEncoding positional = PositionalEncoding::kSinusoidal;  // Transformer positions
  int max_len = 64;                            // longest window the Transformer accepts (>= window length)

  // Every problem with the configuration (empty = valid).
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
};

// "gru" | "lstm" | "transformer".
ClassifierType parse_classifier_type(const std::string& name);
// The name accepted by parse_classifier_type.
std::string to_string(ClassifierType type);
// "sinusoidal" | "learned" | "none".
PositionalEncoding parse_positional_encoding(const std::string& name);
// The name accepted by parse_positional_encoding.
std::string to_string(PositionalEncoding pe);

// The lock held while libtorch's global generator is seeded and drawn from for initial
// weights (every classifier construction here, and SAFE / LogpZO / FIPER's): with it,
// fits may run in parallel threads and still give the same weights as one by one.
std::mutex& global_generator_mutex();

// For one initialisation: holds global_generator_mutex(), seeds libtorch's global
// generator with `seed`, and restores the generator's previous state when it ends, so
// what the caller's thread draws afterwards does not depend on which fits ran.
class ScopedGlobalSeed {
 public:
  explicit ScopedGlobalSeed(std::uint64_t seed);
  ~ScopedGlobalSeed();
  ScopedGlobalSeed(const ScopedGlobalSeed&) = delete;
  ScopedGlobalSeed& operator=(const ScopedGlobalSeed&) = delete;

 private:
  std::lock_guard<std::mutex> lock_;
  at::Tensor saved_;
};

namespace detail {
struct ClassifierNetBox;  // holds the libtorch module (src/detect/classifier_net.h)
}

// A classifier instance: the network and its configuration. Copies share the network;
// use clone() for an independent copy. Inference (logits/probabilities) is const and
// safe to call from several threads once training is over (eval mode, no autograd).
class Classifier {
 public:
  // A freshly initialised network (parameters drawn from a generator seeded with seed).
  Classifier(const ClassifierConfig& cfg, uint64_t seed);
  // The architecture.
  const ClassifierConfig& config() const { return cfg_; }

  // Logits (B, L) for right-padded windows x (B, L, F) float32 and valid (B, L) bool
  // (true on real steps, a prefix of each row). Records autograd when in training mode.
  at::Tensor logits(const at::Tensor& x, const at::Tensor& valid) const;
  // Probabilities sigmoid(logits) (B, L) without autograd (dropout follows the current mode).
  at::Tensor probabilities(const at::Tensor& x, const at::Tensor& valid) const;
  // Probabilities (len,) of one unpadded window of len steps (row-major len x F floats, normalised).
  void window_probabilities(const float* x, std::size_t len, float* p_out) const;

  // Switches dropout on (training) or off (evaluation; the default after construction).
  void set_training(bool on);
  // Seeds the network's own dropout generator (needed before training with dropout > 0);
  // libtorch's global generator is never drawn from after construction.
  void seed_dropout(std::uint64_t seed);
  // True in training mode.
  bool training() const;
  // Parameters and persistent buffers by dotted name (what save/load store).
  std::vector<std::pair<std::string, at::Tensor>> named_tensors() const;
  // Trainable parameters.
  std::vector<at::Tensor> parameters() const;
  // Copies values into the named tensors; throws naming a missing, extra or mis-shaped tensor.
  void load_tensors(const std::vector<std::pair<std::string, at::Tensor>>& tensors);
  // A deep copy with its own network.
  Classifier clone() const;

 private:
  Classifier() = default;
  ClassifierConfig cfg_;
  std::shared_ptr<detail::ClassifierNetBox> net_;
};

}  // namespace guard
