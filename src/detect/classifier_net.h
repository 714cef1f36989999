// The libtorch module behind guard::Classifier (private).
//
// Every random draw of training (dropout) comes from the net's own generator,
// never from libtorch's global one, so classifiers may train in parallel threads
// and a fixed seed still gives the same network. That is why the recurrent
// stacks and the Transformer layers are built here from single-layer pieces:
// libtorch's multi-layer GRU/LSTM and TransformerEncoderLayer draw their
// dropout masks from the global generator.
#pragma once

#include <torch/torch.h>

#include "guard/detect/classifier.h"

namespace guard::detail {

// Inverted dropout with masks from `gen` (identity when !training or p == 0).
torch::Tensor dropout(const torch::Tensor& x, double p, bool training, at::Generator* gen);

// Post-norm Transformer encoder layer with PyTorch's TransformerEncoderLayer
// semantics (ReLU feed-forward; dropout on the attention weights, after the
// attention and inside and after the feed-forward):
//   x = norm1(x + drop(MHA(x))),  x = norm2(x + drop(W2 drop(relu(W1 x)))).
// Padded keys get the lowest float instead of -inf: a row whose keys are all padding
// attends uniformly where PyTorch gives NaN (never the case for the prefix-valid windows here).
struct EncoderLayerImpl : torch::nn::Module {
  EncoderLayerImpl(int d_model, int heads, int ff_dim, double dropout);
  // x: (B, L, d), pad: (B, L) true on padding (or undefined).
  torch::Tensor forward(const torch::Tensor& x, const torch::Tensor& pad, at::Generator* gen);

  int heads;
  double p;
  torch::nn::Linear in_proj{nullptr}, out_proj{nullptr}, linear1{nullptr}, linear2{nullptr};
  torch::nn::LayerNorm norm1{nullptr}, norm2{nullptr};
};
TORCH_MODULE(EncoderLayer);

// Recurrent or Transformer backbone + linear head producing per-step logits.
struct ClassifierNetImpl : torch::nn::Module {
  explicit ClassifierNetImpl(const ClassifierConfig& cfg);
  // x: (B, L, F), valid: (B, L) bool -> logits (B, L). In training mode with
  // dropout > 0 the dropout generator must have been set (seed_dropout).
  torch::Tensor forward(const torch::Tensor& x, const torch::Tensor& valid);
  void seed_dropout(std::uint64_t seed);

  ClassifierConfig cfg;
  std::vector<torch::nn::GRU> gru;            // one single-layer GRU per layer
  std::vector<torch::nn::LSTM> lstm;          // one single-layer LSTM per layer
  torch::nn::Linear input_proj{nullptr};      // F -> hidden (Transformer)
  std::vector<EncoderLayer> encoder;          // Transformer layers
  torch::Tensor pos_table;                    // (max_len, hidden) sinusoidal buffer or learned parameter
  torch::nn::Linear head{nullptr};            // hidden -> 1
  c10::optional<at::Generator> gen;           // dropout masks (set by seed_dropout)
};
TORCH_MODULE(ClassifierNet);

}  // namespace guard::detail

namespace guard::detail {
// The holder guard::Classifier points to (keeps the module handle alive).
struct ClassifierNetBox {
  ClassifierNet net;
};
}  // namespace guard::detail
