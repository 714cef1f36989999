// Flow-matching training of Pi0 (pi0/train.h) on the SmolVLA trainer's shared pieces
// (policies/smolvla/train_batch.h).
#include "guard/policies/pi0/train.h"

#include <ATen/CPUGeneratorImpl.h>
#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <stdexcept>
#include <utility>

#include "guard/io/safetensors.h"
#include "guard/policies/pi0/checkpoint.h"
#include "guard/policies/pi0/preprocess.h"
#include "guard/policies/smolvla/preprocess.h"
#include "guard/policies/tensor_io.h"
#include "policies/smolvla/train_batch.h"

namespace guard {
namespace pi0 {

namespace fs = std::filesystem;
using json = nlohmann::json;
using smolvla::BatchDraw;
using smolvla::detail::mix;

// ---- tokenizer and config ----

std::string train_instruction_tokenizer(const std::vector<std::string>& instructions, const std::string& dir,
                                        std::int64_t vocab_size, const std::string& model_type) {
  if (model_type != "bpe" && model_type != "unigram")
    throw std::invalid_argument("train_instruction_tokenizer: model_type must be 'bpe' or 'unigram', got '" + model_type + "'");
  if (instructions.empty()) throw std::invalid_argument("train_instruction_tokenizer: no instructions");
  if (vocab_size < 8) throw std::invalid_argument("train_instruction_tokenizer: vocab_size must be >= 8, got " + std::to_string(vocab_size));
  std::vector<std::string> texts = instructions;
  std::sort(texts.begin(), texts.end());
  texts.erase(std::unique(texts.begin(), texts.end()), texts.end());
  fs::create_directories(dir);
  const std::string corpus = (fs::path(dir) / "corpus.txt").string();
  {
    std::ofstream f(corpus, std::ios::trunc);
    for (const auto& t : texts) {
      if (t.find('\n') != std::string::npos)
        throw std::invalid_argument("train_instruction_tokenizer: an instruction contains a newline: '" + t + "'");
      f << t << "\n";
    }
    if (!f) throw std::runtime_error(corpus + ": cannot write the tokenizer corpus");
  }
  const std::string prefix = (fs::path(dir) / "spm").string();
  train_sentencepiece({{"input", corpus},
                       {"model_prefix", prefix},
                       {"vocab_size", std::to_string(vocab_size)},
                       {"hard_vocab_limit", "false"},
                       {"model_type", model_type},
                       {"character_coverage", "1.0"},
                       {"pad_id", "0"},
                       {"unk_id", "1"},
                       {"bos_id", "2"},
                       {"eos_id", "3"},
                       {"user_defined_symbols", "\n"},
                       {"normalization_rule_name", "identity"},
                       {"add_dummy_prefix", "false"},
                       {"remove_extra_whitespaces", "false"},
                       {"minloglevel", "2"}});
  return prefix + ".model";
}

Pi0Config training_config(const std::string& name, const std::vector<Demo>& demos, const Pi0Tokenizer& tokenizer) {
  if (demos.empty()) throw std::invalid_argument("training_config: no demonstrations");
  const Demo& d = demos[0];
  Pi0Config c = Pi0Config::tiny();
  if (name == "tiny") {
    c.chunk_size = 5;
    c.n_action_steps = 4;
  } else if (name == "small") {
    auto& v = c.vision;
    v.image_size = 64; v.patch_size = 16; v.width = 64; v.n_layers = 2; v.n_heads = 2; v.mlp_dim = 128;
    auto& t = c.text;
    t.width = 128; t.n_layers = 4; t.n_heads = 4; t.n_kv_heads = 1; t.head_dim = 32; t.mlp_dim = 256;
    c.expert = t;
    c.expert.width = 96; c.expert.mlp_dim = 192;
    c.chunk_size = 10;
    c.n_action_steps = 8;  // executed per chunk of 10 (< chunk, as STAC needs), as SmolVLA's small
    c.num_steps = 10;
    c.max_state_dim = 32;
    c.max_action_dim = 32;
    c.tokenizer_max_length = 16;
  } else {
    throw std::invalid_argument("training_config: unknown config '" + name + "', expected small or tiny");
  }
  c.vocab_size = tokenizer.vocab_size();
  // every instruction whole: [<bos>] + pieces + "\n"
  for (const auto& demo : demos)
    c.tokenizer_max_length = std::max<std::int64_t>(
        c.tokenizer_max_length, static_cast<std::int64_t>(tokenizer.encode_plain(demo.instruction).size()) + 2);
  c.n_cameras = static_cast<std::int64_t>(d.cameras.size());
  c.camera_keys.clear();
  const char* names[] = {"observation.images.agentview", "observation.images.eye_in_hand"};
  for (std::int64_t i = 0; i < c.n_cameras; ++i)
    c.camera_keys.push_back(i < 2 ? names[i] : "observation.images.camera" + std::to_string(i + 1));
  c.state_dim = d.state_dim;
  c.action_dim = d.action_dim;
  c.max_state_dim = std::max(c.max_state_dim, d.state_dim);
  c.max_action_dim = std::max(c.max_action_dim, d.action_dim);
  c.validate();
  return c;
}

Normalizer fit_normalizer(const std::vector<Demo>& demos, const Pi0Config& config) {
  return smolvla::fit_mean_std(demos, config.state_key, config.action_key);
}

// ---- loss ----

smolvla::FlowError flow_matching_error(Pi0& policy, const Pi0Inputs& inputs, const at::Tensor& state,
                                       const at::Tensor& actions, const at::Tensor& valid, std::int64_t M,
                                       at::Generator& gen, const at::Tensor& dim_weights) {
  if (state.dim() != 2 || state.size(0) != actions.size(0) || state.size(1) != policy.config().max_state_dim) {
    std::ostringstream os;
    os << "flow_matching_error: state has shape " << state.sizes() << ", expected (" << actions.size(0) << ", "
       << policy.config().max_state_dim << ")";
    throw std::invalid_argument(os.str());
  }
  return smolvla::flow_matching_terms(actions, valid, M, gen, dim_weights, [&](const at::Tensor& x_t, const at::Tensor& t) {
    const auto cache = policy.encode(inputs).cache.tile_batch(M);
    const auto s = M > 1 ? state.repeat({M, 1}) : state;
    return policy.expert().forward(x_t, t, s, cache).velocity;
  });
}

// ---- trainer ----

struct Pi0Trainer::Impl {
  Pi0* policy = nullptr;
  const std::vector<Demo>* demos = nullptr;
  smolvla::TrainConfig cfg;
  std::vector<std::int64_t> shifts;  // per camera (smolvla::camera_shifts)
  smolvla::OptimizerState opt;  // the trained parameters, their AdamW moments, the step count
  std::unique_ptr<smolvla::FrameSampler> sampler;
  std::map<std::string, Pi0Tokens> tokens;  // instruction -> tokens

  // The groups of step s: the generator and the order of its draws are the SmolVLA trainer's
  // (per sample and camera the shift offsets, then the state noise, group after group).
  std::vector<Pi0Batch> batch_for(std::int64_t s) const {
    const auto& c = policy->config();
    auto gen = at::detail::createCPUGenerator(mix(cfg.seed ^ 0x5eed, static_cast<std::uint64_t>(s)));
    std::vector<Pi0Batch> out;
    for (const BatchDraw& draw : sampler->draws_for(s)) {
      const auto n_g = static_cast<std::int64_t>(draw.samples.size());
      Pi0Batch b;
      b.instruction = draw.instruction;
      b.inputs.images = smolvla::group_images(
          *demos, draw, c.n_cameras, c.vision.image_size,
          [](const at::Tensor& f, std::int64_t side) { return preprocess_frames_u8(f, side); }, shifts, gen);
      b.state = policy->normalize_state(smolvla::group_states(*demos, draw, c.state_dim));
      smolvla::add_state_noise(b.state, c.state_dim, cfg.state_noise, gen);
      const Pi0Tokens& tok = tokens.at(draw.instruction);
      auto lang = smolvla::language_tensors(tok.ids, tok.mask, n_g);
      b.inputs.tokens = std::move(lang.tokens);
      b.inputs.token_mask = std::move(lang.mask);
      auto chunks = smolvla::group_action_chunks(*demos, draw, c.chunk_size, c.max_action_dim, c.action_dim,
                                                 [&](const at::Tensor& chunk) {
                                                   return policy->normalizer().normalize(c.action_key, chunk);
                                                 });
      b.actions = std::move(chunks.actions);
      b.valid = std::move(chunks.valid);
      out.push_back(std::move(b));
    }
    return out;
  }

  // Mean over every valid (sample, step) of the batch of the weighted squared error (as SmolVLA's).
  torch::Tensor loss_for(std::int64_t s) {
    const auto& c = policy->config();
    const auto dim_weights = smolvla::padding_weights(c.action_dim, c.max_action_dim, cfg.padding_loss);
    auto gen = at::detail::createCPUGenerator(mix(cfg.seed ^ 0xf10f, static_cast<std::uint64_t>(s)));
    smolvla::FlowError pooled;
    for (auto& b : batch_for(s))
      pooled.add(flow_matching_error(*policy, b.inputs, b.state, b.actions, b.valid, cfg.flow_samples, gen, dim_weights));
    return pooled.mean();
  }
};

Pi0Trainer::Pi0Trainer(Pi0& policy, const Pi0Tokenizer& tokenizer, const std::vector<Demo>& demos,
                       const smolvla::TrainConfig& config)
    : impl_(std::make_unique<Impl>()) {
  auto p = config.problems();
  if (!p.empty()) throw std::invalid_argument(p[0]);
  if (config.freeze != "none")
    throw std::invalid_argument("pi0 trainer: freeze '" + config.freeze + "' is SmolVLA's (its parts); Pi0 trains every parameter");
  if (config.ema_decay != 0)
    throw std::invalid_argument("pi0 trainer: ema_decay is the SmolVLA trainer's; Pi0's keeps no moving average (0)");
  if (demos.empty()) throw std::invalid_argument("pi0 trainer: no demonstrations");
  const auto& c = policy.config();
  smolvla::check_demos_fit(demos, c.n_cameras, c.state_dim, c.action_dim, "pi0 trainer");
  if (tokenizer.vocab_size() > c.vocab_size)
    throw std::invalid_argument("pi0 trainer: the tokenizer has " + std::to_string(tokenizer.vocab_size()) +
                                " pieces, the model's vocabulary " + std::to_string(c.vocab_size));
  impl_->policy = &policy;
  impl_->demos = &demos;
  impl_->cfg = config;
  impl_->shifts = smolvla::camera_shifts(config.shift_pixels, config.camera_shift_pixels, c.n_cameras);
  impl_->sampler =
      std::make_unique<smolvla::FrameSampler>(demos, config.sampling, config.batch_size, config.tasks_per_batch, config.seed);
  for (const auto& d : demos)
    if (!impl_->tokens.count(d.instruction)) impl_->tokens[d.instruction] = tokenizer.encode(d.instruction, c.tokenizer_max_length);
  policy.set_trainable(true);
  impl_->opt = smolvla::OptimizerState(policy.named_parameters());
}

Pi0Trainer::~Pi0Trainer() = default;

std::int64_t Pi0Trainer::steps_done() const { return impl_->opt.step; }

double Pi0Trainer::loss_of_step(std::int64_t s) {
  torch::NoGradGuard ng;
  return impl_->loss_for(s).item<double>();
}

std::vector<BatchDraw> Pi0Trainer::batch_draws(std::int64_t s) const { return impl_->sampler->draws_for(s); }

std::vector<Pi0Batch> Pi0Trainer::batch(std::int64_t s) const { return impl_->batch_for(s); }

smolvla::TrainStep Pi0Trainer::step() {
  auto& I = *impl_;
  const auto& cfg = I.cfg;
  const std::int64_t s = I.opt.step;
  auto loss = I.loss_for(s);
  const double lr = cfg.lr_at(s);
  const double norm =
      I.opt.apply(loss, lr, smolvla::AdamW{cfg.beta1, cfg.beta2, cfg.adam_eps, cfg.weight_decay, cfg.grad_clip_norm});
  return {I.opt.step, loss.item<double>(), lr, norm};
}

std::string Pi0Trainer::save_checkpoint(const std::string& dir, const std::string& tokenizer_model) {
  auto& I = *impl_;
  char name[32];
  std::snprintf(name, sizeof(name), "%06lld", static_cast<long long>(I.opt.step));
  const fs::path step_dir = fs::path(dir) / "checkpoints" / name;
  Pi0SaveOptions o;
  o.tokenizer_model = tokenizer_model;
  fs::create_directories(step_dir / "pretrained_model");
  save_pi0(*I.policy, (step_dir / "pretrained_model").string(), o);
  I.opt.save(step_dir / "training_state", I.cfg.seed);
  smolvla::point_last_at(dir, name);
  return step_dir.string();
}

void Pi0Trainer::resume(const std::string& step_dir) {
  auto& I = *impl_;
  const fs::path sd(step_dir);
  const auto st = io::read_safetensors((sd / "pretrained_model" / "model.safetensors").string());
  {
    torch::NoGradGuard ng;
    load_pi0_parameters(*I.policy, to_tensors(st));
  }
  I.opt.restore(sd / "training_state");
}

// ---- job ----

std::string train_config_json(const Pi0TrainJob& job, const Pi0Config& c) {
  const smolvla::TrainConfig& t = job.train;
  const auto gemma = [](const GemmaConfig& g) {
    return json{{"width", g.width}, {"n_layers", g.n_layers}, {"n_heads", g.n_heads}, {"n_kv_heads", g.n_kv_heads},
                {"head_dim", g.head_dim}, {"mlp_dim", g.mlp_dim}};
  };
  json j = {
      {"dataset", {{"demos", job.demos_path}, {"state_dims", job.state_dims}}},
      {"policy",
       {{"type", "pi0"},
        {"config", job.config_name},
        {"vision",
         {{"image_size", c.vision.image_size}, {"patch_size", c.vision.patch_size}, {"width", c.vision.width},
          {"n_layers", c.vision.n_layers}, {"n_heads", c.vision.n_heads}, {"mlp_dim", c.vision.mlp_dim}}},
        {"text", gemma(c.text)},
        {"expert", gemma(c.expert)},
        {"chunk_size", c.chunk_size},
        {"n_action_steps", c.n_action_steps},
        {"num_steps", c.num_steps},
        {"tokenizer_max_length", c.tokenizer_max_length},
        {"parameters", pi0_parameter_count(c).total()}}},
      {"output_dir", job.out_dir},
      {"resume", job.resume},
      {"tokenizer", {{"type", "sentencepiece_bpe"}, {"vocab_bound", job.spm_vocab}, {"vocab_size", c.vocab_size}}}};
  j.update(smolvla::train_config_fields(t));  // optimiser, schedule, batches: the SmolVLA job's fields
  return j.dump(2);
}

smolvla::TrainStep run_train_job(const Pi0TrainJob& job, const std::function<void(std::int64_t, std::int64_t, double)>& progress) {
  auto demos = smolvla::load_demos(job.demos_path);
  if (job.state_dims < 0) throw std::invalid_argument("train job: state_dims must be >= 0 (0: all), got " + std::to_string(job.state_dims));
  std::unique_ptr<Pi0> policy;
  std::unique_ptr<Pi0Tokenizer> tok;
  std::string tok_model;
  const fs::path last = fs::path(job.out_dir) / "checkpoints" / "last";
  if (job.resume) {
    if (!fs::exists(last)) throw std::runtime_error(last.string() + ": no checkpoint to resume from");
    const fs::path model_dir = last / "pretrained_model";
    policy = load_pi0(model_dir.string());
    tok_model = fs::canonical(find_pi0_tokenizer(model_dir.string())).string();
    tok = std::make_unique<Pi0Tokenizer>(tok_model);
    smolvla::keep_state_dims(demos, policy->config().state_dim);  // the checkpoint says what it was trained on
  } else {
    if (job.state_dims > 0) smolvla::keep_state_dims(demos, job.state_dims);
    std::vector<std::string> texts;
    for (const auto& d : demos) texts.push_back(d.instruction);
    tok_model = train_instruction_tokenizer(texts, (fs::path(job.out_dir) / "tokenizer").string(), job.spm_vocab);
    tok = std::make_unique<Pi0Tokenizer>(tok_model);
    policy = std::make_unique<Pi0>(training_config(job.config_name, demos, *tok), job.train.seed);
    policy->normalizer() = fit_normalizer(demos, policy->config());
  }
  Pi0Trainer trainer(*policy, *tok, demos, job.train);
  if (job.resume) trainer.resume(fs::canonical(last).string());
  Pi0TrainJob recorded = job;
  recorded.state_dims = policy->config().state_dim;
  const std::string config_text = train_config_json(recorded, policy->config());
  smolvla::TrainLoop loop;  // the SmolVLA job's loop: log, checkpoints, resume, loss.png
  loop.step = [&] { return trainer.step(); };
  loop.steps_done = [&] { return trainer.steps_done(); };
  loop.save = [&] {
    smolvla::write_train_config(fs::path(trainer.save_checkpoint(job.out_dir, tok_model)) / "pretrained_model", config_text);
  };
  return smolvla::run_training_loop(job.out_dir, job.train, job.resume, loop, progress);
}

}  // namespace pi0
}  // namespace guard
