// guard bench train: seconds per training step of a SmolVLA config for several worker-thread
// counts (TrainConfig::threads: a batch's instruction groups run their forward and backward in
// parallel), each from the same seeded weights and batches, in one process, with the ratio to
// the first count and whether every count took the same steps (it must: the gradients are
// summed in group order). On --demos FILE (train-policy's HDF5 layout) it times the action
// stage and, when the demos carry grounding rows, the VLM stage; without, synthetic demos.
#include <ATen/Parallel.h>

#include <chrono>
#include <cstdio>
#include <memory>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>
#include <string>
#include <vector>

#include "command.h"
#include "guard/policies/smolvla/policy.h"
#include "guard/policies/smolvla/tokenizer.h"
#include "guard/policies/smolvla/train.h"
#include "guard/policies/smolvla/vlm_stage.h"

namespace {

using namespace guard::smolvla;

struct Options {
  std::string demos;  // empty: synthetic
  std::string config = "small";
  std::string threads = "1,2";
  std::int64_t batch = 32;
  std::int64_t tasks_per_batch = 8;
  std::int64_t state_dims = 4;
  int steps = 20;   // timed steps per run
  int warmup = 3;   // untimed steps before
  std::uint64_t seed = 0;
  bool json = false;
};

// n_tasks instructions x per_task demos of T steps: random frames, states and actions.
std::vector<Demo> synthetic_demos(int n_tasks, int per_task, int T, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_int_distribution<int> px(0, 255);
  std::normal_distribution<float> g(0.f, 1.f);
  const char* colours[] = {"red", "green", "blue", "yellow"};
  const char* goals[] = {"in the bowl", "on the left plate", "on the right plate", "in the basket"};
  std::vector<Demo> out;
  for (int k = 0; k < n_tasks; ++k)
    for (int i = 0; i < per_task; ++i) {
      Demo d;
      d.instruction = std::string("put the ") + colours[k % 4] + " cube " + goals[(k / 4) % 4];
      d.steps = T, d.height = 64, d.width = 64, d.state_dim = 4, d.action_dim = 4;
      for (int c = 0; c < 2; ++c) {
        std::vector<std::uint8_t> f(static_cast<std::size_t>(T * 64 * 64 * 3));
        for (auto& v : f) v = static_cast<std::uint8_t>(px(rng));
        d.cameras.push_back(std::move(f));
      }
      for (int t = 0; t < T * 4; ++t) d.state.push_back(g(rng)), d.actions.push_back(g(rng));
      out.push_back(std::move(d));
    }
  return out;
}

std::vector<int> parse_counts(const std::string& s) {
  std::vector<int> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    int v = 0;
    try {
      v = std::stoi(item);
    } catch (...) {
      v = 0;
    }
    if (v < 1) throw std::invalid_argument("bench train: --threads must list counts >= 1, e.g. 1,2; got '" + s + "'");
    out.push_back(v);
  }
  if (out.empty()) throw std::invalid_argument("bench train: --threads is empty");
  return out;
}

struct Timed {
  double seconds_per_step = 0;
  std::vector<double> losses;
};

// warmup + steps calls of step(); seconds per timed step and every loss.
template <typename Step>
Timed time_steps(const Options& o, Step&& step) {
  Timed r;
  for (int i = 0; i < o.warmup; ++i) r.losses.push_back(step());
  const auto t0 = std::chrono::steady_clock::now();
  for (int i = 0; i < o.steps; ++i) r.losses.push_back(step());
  r.seconds_per_step = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / o.steps;
  return r;
}

void run(const Options& o) {
  at::set_num_threads(1);
  const auto counts = parse_counts(o.threads);
  auto demos = o.demos.empty() ? synthetic_demos(8, 6, 40, o.seed) : load_demos(o.demos);
  if (o.state_dims > 0) keep_state_dims(demos, o.state_dims);
  std::vector<std::string> texts;
  for (const auto& d : demos) texts.push_back(d.instruction);
  const Tokenizer tok = Tokenizer::train_byte_level_bpe(texts, 512);
  const auto c = training_config(o.config, demos, tok.vocab_size());
  const bool grounded = !demos.empty() && demos[0].grounding_dim > 0;
  nlohmann::json runs = nlohmann::json::array();
  for (const std::string stage : {"action", "vlm"}) {
    if (stage == "vlm" && !grounded) continue;
    Timed first;
    for (int threads : counts) {
      SmolVLA policy(c, o.seed);
      policy.normalizer() = fit_normalizer(demos, c);
      Timed t;
      if (stage == "action") {
        TrainConfig cfg;
        cfg.steps = o.warmup + o.steps;
        cfg.batch_size = o.batch;
        cfg.tasks_per_batch = o.tasks_per_batch;
        cfg.lr = 5e-4;
        cfg.seed = o.seed;
        cfg.threads = threads;
        Trainer trainer(policy, tok, demos, cfg);
        t = time_steps(o, [&] { return trainer.step().loss; });
      } else {
        VlmStageConfig cfg;
        cfg.steps = o.warmup + o.steps;
        cfg.batch_size = o.batch;
        cfg.tasks_per_batch = o.tasks_per_batch;
        cfg.seed = o.seed;
        cfg.threads = threads;
        VlmStage vlm(policy, tok, demos, cfg);
        t = time_steps(o, [&] { return vlm.step().loss; });
      }
      if (first.losses.empty()) first = t;
      runs.push_back({{"stage", stage},
                      {"threads", threads},
                      {"seconds_per_step", t.seconds_per_step},
                      {"speedup_vs_first", first.seconds_per_step / t.seconds_per_step},
                      {"same_losses_as_first", t.losses == first.losses}});
    }
  }
  nlohmann::json out = {{"config", o.config},
                        {"demos", o.demos.empty() ? "synthetic (8 instructions x 6 demos x 40 steps)" : o.demos},
                        {"batch", o.batch},
                        {"tasks_per_batch", o.tasks_per_batch},
                        {"timed_steps", o.steps},
                        {"warmup_steps", o.warmup},
                        {"libtorch_threads_per_worker", 1},
                        {"runs", runs}};
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("config %s, batch %lld, %lld instructions per batch, %d timed steps after %d\n", o.config.c_str(),
              static_cast<long long>(o.batch), static_cast<long long>(o.tasks_per_batch), o.steps, o.warmup);
  std::printf("| stage | worker threads | s per step | speed-up vs the first | same losses |\n|---|---|---|---|---|\n");
  for (const auto& r : runs)
    std::printf("| %s | %d | %.4f | %.2fx | %s |\n", r["stage"].get<std::string>().c_str(), r["threads"].get<int>(),
                r["seconds_per_step"].get<double>(), r["speedup_vs_first"].get<double>(),
                r["same_losses_as_first"].get<bool>() ? "yes" : "NO");
}

void setup(CLI::App& root) {
  auto opts = std::make_shared<Options>();
  auto* cmd = guard_cli::bench_group(root).add_subcommand(
      "train", "Seconds per SmolVLA training step (action stage, VLM stage) for several worker-thread counts");
  cmd->add_option("--demos", opts->demos, "HDF5 demonstrations (train-policy's layout; default: synthetic ones)");
  cmd->add_option("--config", opts->config, "small | tiny");
  cmd->add_option("--threads", opts->threads, "Comma-separated worker-thread counts, the first the reference");
  cmd->add_option("--batch", opts->batch, "Batch size")->check(guard_cli::Positive);
  cmd->add_option("--tasks-per-batch", opts->tasks_per_batch, "Instruction groups per batch")->check(guard_cli::Positive);
  cmd->add_option("--state-dims", opts->state_dims, "Leading state components kept (0: all)")->check(guard_cli::NonNegative);
  cmd->add_option("--steps", opts->steps, "Timed steps per run")->check(guard_cli::Positive);
  cmd->add_option("--warmup", opts->warmup, "Untimed steps before")->check(guard_cli::NonNegative);
  cmd->add_option("--seed", opts->seed, "Seed of the weights, batches and synthetic demos");
  cmd->add_flag("--json", opts->json, "Print JSON instead of the table");
  cmd->callback([opts] { run(*opts); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
