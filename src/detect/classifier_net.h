// The libtorch module behind guard::Classifier (private).
#pragma once

#include <torch/torch.h>

#include "guard/detect/classifier.h"

namespace guard::detail {

// Recurrent or Transformer backbone + linear head producing per-step logits.
struct ClassifierNetImpl : torch::nn::Module {
  explicit ClassifierNetImpl(const ClassifierConfig& cfg);
  // x: (B, L, F), valid: (B, L) bool -> logits (B, L).
  torch::Tensor forward(const torch::Tensor& x, const torch::Tensor& valid);

  ClassifierConfig cfg;
  torch::nn::GRU gru{nullptr};
  torch::nn::LSTM lstm{nullptr};
  torch::nn::Linear input_proj{nullptr};      // F -> hidden (Transformer)
  torch::nn::TransformerEncoder encoder{nullptr};
  torch::Tensor pos_table;                    // (max_len, hidden) sinusoidal buffer or learned parameter
  torch::nn::Dropout drop{nullptr};
  torch::nn::Linear head{nullptr};            // hidden -> 1
};
TORCH_MODULE(ClassifierNet);

}  // namespace guard::detail

namespace guard::detail {
// The holder guard::Classifier points to (keeps the module handle alive).
struct ClassifierNetBox {
  ClassifierNet net;
};
}  // namespace guard::detail
