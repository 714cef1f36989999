// What the closed loop needs from a frozen VLA policy: encode an observation
// into the prefix KV cache (with modality labels), the flow action head that
// reads it, the features the baselines consume, and the conversion of a chunk
// into simulator actions. SmolVLA (smolvla_loop_policy.h) and Pi0
// (pi0_loop_policy.h) implement it, load_loop_policy (loop_policy_loader.h)
// picks one for a folder; the tests use small doubles.
//
// The head of one observation: SmolVLA's expert reads only the cache (the
// state is a prefix token), so one head serves every observation. Pi0's
// expert also reads the state (the first suffix token), so its encode()
// returns the head bound to that observation's state in
// EncodedObservation::head. Code holding an encoded observation asks
// head_for(enc), which is right for both and for any thread.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "guard/core/action_head.h"
#include "guard/core/kv_cache.h"
#include "guard/sim/env.h"

namespace guard::rollout {

// One observation, encoded by the VLM prefix.
struct EncodedObservation {
  KVCache cache;          // batch 1, every layer (1, H_kv, N, D), labelled positions
  at::Tensor pooled;      // (1, E) pooled prefix hidden state: the baselines' observation embedding
  at::Tensor embeddings;  // (1, N, E) token embeddings entering the VLM (embedding target); may be undefined
  // The head bound to this observation, where the head reads more than the cache (Pi0: the
  // state, in the expert's suffix); null where LoopPolicy::head() serves every observation.
  // Shared, so that a probe in flight on another thread keeps it alive.
  std::shared_ptr<FlowActionHead> head;
};

// How a chunk's gripper dimension becomes the simulator's grip command (to_env_actions):
//   kContinuous  the value, clipped to [-1, 1] (the default; every run before this option);
//   kBinary      +1 (close) where the value is > 0, else -1 (open): the two commands the
//                scripted expert sends, so a value the flow leaves between them (a weaker
//                squeeze: the fingers are position-controlled) is not executed as such.
enum class GripperMode { kContinuous, kBinary };
// "continuous" / "binary"; parse throws std::invalid_argument naming the expected values.
GripperMode parse_gripper_mode(const std::string& s);
const char* gripper_mode_name(GripperMode m);

// The expert's outputs at one flow step, with the baselines' features.
struct HeadFeatures {
  at::Tensor velocity;      // (B, H, A)
  at::Tensor pre_velocity;  // (B, H, W) final hidden state before the output projection
};

class LoopPolicy {
 public:
  virtual ~LoopPolicy() = default;

  // Runs the VLM prefix on an observation (no autograd).
  virtual EncodedObservation encode(const sim::Observation& obs) = 0;
  // The prefix cache (B, ...) recomputed from embeddings (B, N, E), e.g. with
  // mean-ablated token embeddings; differentiable with respect to them.
  // Only called when supports_embedding_target().
  virtual KVCache cache_from_embeddings(const at::Tensor& embeddings, const std::vector<TokenKind>& kinds) = 0;
  // True when encode() fills embeddings and cache_from_embeddings works.
  virtual bool supports_embedding_target() const = 0;

  // The flow action head reading the cache (frozen). A policy whose head depends on the
  // observation beyond the cache returns the one bound by the calling thread's last
  // encode() (Pi0LoopPolicy); prefer head_for(enc).
  virtual FlowActionHead& head() = 0;
  // The head of an encoded observation: enc.head when set, else head().
  FlowActionHead& head_for(const EncodedObservation& enc) { return enc.head ? *enc.head : head(); }
  // The chunk length H and padded action width A of the head's chunks (1, H, A), known
  // before any observation is encoded.
  virtual std::int64_t chunk_size() { return head().chunk_size(); }
  virtual std::int64_t action_dim() { return head().action_dim(); }
  // velocity and pre-velocity features at (x_t, t) under enc's cache and head (no autograd);
  // the batch-1 cache (and Pi0's state) is shared by every row of x_t.
  virtual HeadFeatures head_features(const at::Tensor& x_t, const at::Tensor& t, const EncodedObservation& enc) = 0;

  // Simulator actions of the first n of a chunk (1, H, A) in the policy's
  // (normalised, padded) action space: unnormalised, unpadded, clipped to [-1, 1].
  virtual std::vector<sim::Action> to_env_actions(const at::Tensor& chunk, int n) = 0;

  // Actions executed from each chunk before the next policy call.
  virtual int n_action_steps() const = 0;
  // How to_env_actions turns the gripper dimension into the grip command (fixed at construction).
  virtual GripperMode gripper_mode() const { return GripperMode::kContinuous; }
  // Euler steps K of action generation.
  virtual int n_flow_steps() const = 0;

  // A digest of everything that decides how the policy acts (weights,
  // normalisation, the tokens of the suite's instructions), for the run
  // fingerprint a rollout file records; "" when the policy cannot say.
  virtual std::string identity() { return ""; }
};

}  // namespace guard::rollout
