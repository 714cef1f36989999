// guard slurm rollout / evaluate / status / resubmit: the rollouts and the
// evaluation's search as Slurm job arrays (docs/scale-out.md).
//
// A subcommand group rather than a --slurm mode on each command: the job
// scripts, the work folder with its state file, status and resubmission are
// one concern of their own, and the commands the jobs run stay exactly the
// one-machine commands (guard rollout --shard i/N --resume, guard merge,
// guard evaluate --unit K / --partials DIR), so a cluster run is the sum of
// runs anyone can repeat by hand.
//
// Work folder layout:
//   slurm.json          what was submitted (commands, scripts, job ids, history)
//   jobs/*.sbatch       the job scripts
//   logs/               Slurm's output files
//   status/NAME-i.*     per task: .started (job id, host, time) and .exit (exit code)
//   shards/shard-i.h5   rollout shards          partials/unit-K.json   search units
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cstdio>
#include <ctime>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <sstream>
#include <tuple>
#include <stdexcept>
#include <string>
#include <vector>

#include "command.h"
#include "guard/io/hdf5.h"
#include "guard/io/record_store.h"

namespace {

namespace fs = std::filesystem;
using nlohmann::json;

// sbatch options passed through to every job script.
struct SbatchOptions {
  std::string partition, account, time, mem, constraint, gpus, qos;
  int cpus = 0;                     // --cpus-per-task (0: Slurm's default)
  int max_parallel = 0;             // array throttle %K (0: none)
  std::vector<std::string> extra;   // raw "#SBATCH" arguments, e.g. --exclusive

  // (sbatch flag, value) of every option that is set, max_parallel and extra aside.
  std::vector<std::pair<std::string, std::string>> fields() const {
    std::vector<std::pair<std::string, std::string>> f;
    for (const auto& [flag, v] : std::vector<std::pair<const char*, std::string>>{
             {"--partition", partition}, {"--account", account}, {"--time", time}, {"--mem", mem},
             {"--constraint", constraint}, {"--gpus", gpus}, {"--qos", qos},
             {"--cpus-per-task", cpus > 0 ? std::to_string(cpus) : std::string()}})
      if (!v.empty()) f.emplace_back(flag, v);
    return f;
  }
  // The "#SBATCH" arguments of a job script.
  std::vector<std::string> lines() const {
    std::vector<std::string> l;
    for (const auto& [flag, v] : fields()) l.push_back(flag + "=" + v);
    l.insert(l.end(), extra.begin(), extra.end());
    return l;
  }
  // The same options as guard slurm's own flags (for a command that submits again).
  std::vector<std::string> cli_args() const {
    std::vector<std::string> a;
    for (const auto& [flag, v] : fields()) a.insert(a.end(), {flag, v});
    if (max_parallel > 0) a.insert(a.end(), {"--max-parallel", std::to_string(max_parallel)});
    for (const auto& e : extra) a.push_back("--sbatch=" + e);
    return a;
  }
  json to_json() const {
    return {{"partition", partition}, {"account", account}, {"time", time},     {"mem", mem},    {"constraint", constraint},
            {"gpus", gpus},           {"qos", qos},         {"cpus", cpus},     {"extra", extra}, {"max_parallel", max_parallel}};
  }
  static SbatchOptions from_json(const json& j) {
    SbatchOptions o;
    o.partition = j.value("partition", "");
    o.account = j.value("account", "");
    o.time = j.value("time", "");
    o.mem = j.value("mem", "");
    o.constraint = j.value("constraint", "");
    o.gpus = j.value("gpus", "");
    o.qos = j.value("qos", "");
    o.cpus = j.value("cpus", 0);
    o.max_parallel = j.value("max_parallel", 0);
    o.extra = j.value("extra", std::vector<std::string>{});
    return o;
  }
  void add_to(CLI::App* cmd) {
    cmd->add_option("--partition", partition, "sbatch --partition");
    cmd->add_option("--account", account, "sbatch --account");
    cmd->add_option("--time", time, "sbatch --time per job (e.g. 2:00:00)");
    cmd->add_option("--mem", mem, "sbatch --mem per job (e.g. 8G)");
    cmd->add_option("--constraint", constraint, "sbatch --constraint");
    cmd->add_option("--gpus", gpus, "sbatch --gpus per job");
    cmd->add_option("--qos", qos, "sbatch --qos");
    cmd->add_option("--cpus-per-task", cpus, "sbatch --cpus-per-task")->check(guard_cli::Positive);
    cmd->add_option("--max-parallel", max_parallel, "At most K array tasks at once (sbatch --array=...%K)")
        ->check(guard_cli::Positive);
    cmd->add_option("--sbatch", extra, "Any other sbatch argument, repeatable (e.g. --sbatch=--exclusive)");
  }
};

// A word quoted for bash.
std::string sh(const std::string& s) {
  if (!s.empty() && s.find_first_not_of("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-+=/.,:%@") ==
                        std::string::npos)
    return s;
  std::string q = "'";
  for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
  return q + "'";
}

std::string join_sh(const std::vector<std::string>& words) {
  std::string s;
  for (const auto& w : words) s += (s.empty() ? "" : " ") + sh(w);
  return s;
}

// This program's absolute path (what the job scripts run).
std::string self_path() {
  std::error_code ec;
  auto p = fs::read_symlink("/proc/self/exe", ec);
  if (ec) throw std::runtime_error("slurm: cannot find this program's path (/proc/self/exe): " + ec.message());
  return p.string();
}

// Runs a command, returning (exit code, stdout).
std::pair<int, std::string> capture(const std::string& command, bool with_stderr = true) {
  std::unique_ptr<FILE, int (*)(FILE*)> p(::popen((command + (with_stderr ? " 2>&1" : " 2>/dev/null")).c_str(), "r"), ::pclose);
  if (!p) throw std::runtime_error("slurm: cannot run " + command);
  std::string out;
  std::array<char, 4096> buf{};
  while (std::fgets(buf.data(), buf.size(), p.get())) out += buf.data();
  const int status = ::pclose(p.release());
  return {WIFEXITED(status) ? WEXITSTATUS(status) : 128, out};
}

std::string trimmed(std::string s) {
  while (!s.empty() && (s.back() == '\n' || s.back() == ' ')) s.pop_back();
  return s;
}

// `sbatch --parsable [args] script` -> the job id.
std::string submit(const std::vector<std::string>& args, const std::string& script) {
  std::vector<std::string> cmd = {"sbatch", "--parsable"};
  cmd.insert(cmd.end(), args.begin(), args.end());
  cmd.push_back(script);
  const auto [rc, out] = capture(join_sh(cmd));
  const auto id = trimmed(out).substr(0, trimmed(out).find(';'));
  if (rc != 0 || id.empty() || id.find_first_not_of("0123456789") != std::string::npos)
    throw std::runtime_error("slurm: " + join_sh(cmd) + " failed (exit " + std::to_string(rc) + "): " + trimmed(out));
  return id;
}

// The value of `--flag V` or `--flag=V` in a command's arguments ("" when absent).
std::string flag_value(const std::vector<std::string>& args, const std::string& flag) {
  for (std::size_t i = 0; i < args.size(); ++i) {
    if (args[i] == flag && i + 1 < args.size()) return args[i + 1];
    if (args[i].rfind(flag + "=", 0) == 0) return args[i].substr(flag.size() + 1);
  }
  return "";
}
bool has_flag(const std::vector<std::string>& args, const std::string& flag) {
  return std::any_of(args.begin(), args.end(), [&](const std::string& a) { return a == flag || a.rfind(flag + "=", 0) == 0; });
}
// args without `--flag V` / `--flag=V`.
std::vector<std::string> without_flag(const std::vector<std::string>& args, const std::string& flag) {
  std::vector<std::string> out;
  for (std::size_t i = 0; i < args.size(); ++i) {
    if (args[i] == flag) { ++i; continue; }
    if (args[i].rfind(flag + "=", 0) == 0) continue;
    out.push_back(args[i]);
  }
  return out;
}

std::string absolute(const std::string& p) { return fs::absolute(p).lexically_normal().string(); }

// One job script. `body` runs under `set -u`; the task's start and exit code are recorded
// in status/ (a TERM from scancel lets the running command end first, then records 143).
std::string job_script(const std::string& name, const std::string& work, const SbatchOptions& sb, const std::string& array,
                       const std::string& body) {
  std::ostringstream s;
  s << "#!/bin/bash\n";
  s << "#SBATCH --job-name=guard-" << name << "\n";
  s << "#SBATCH --output=" << work << "/logs/" << name << (array.empty() ? "-%j.out" : "-%A_%a.out") << "\n";
  if (!array.empty()) s << "#SBATCH --array=" << array << "\n";
  s << "#SBATCH --comment=guard:" << work << "\n";  // guard slurm status JOBID finds the work folder
  for (const auto& l : sb.lines()) s << "#SBATCH " << l << "\n";
  s << "# written by guard slurm (docs/scale-out.md); the commands are the one-machine ones\n";
  s << "set -u\n";
  s << "task=" << (array.empty() ? "0" : "${SLURM_ARRAY_TASK_ID}") << "\n";
  s << "st=" << work << "/status/" << name << "-$task\n";
  s << "echo \"${SLURM_JOB_ID} $(hostname) $(date +%s)\" > \"$st.started\"\n";
  s << "rm -f \"$st.exit\"\n";
  s << "trap 'echo 143 > \"$st.exit\"; exit 143' TERM\n";
  s << "run() {\n" << body << "}\n";
  s << "run\n";
  s << "rc=$?\n";
  s << "echo $rc > \"$st.exit\"\n";
  s << "exit $rc\n";
  return s.str();
}

void write_file(const std::string& path, const std::string& text, bool executable = false) {
  guard_cli::write_text(path, text);
  if (executable) fs::permissions(path, fs::perms::owner_exec | fs::perms::group_exec, fs::perm_options::add);
}

std::string state_path(const std::string& work) { return work + "/slurm.json"; }

json read_state(const std::string& work) {
  std::ifstream f(state_path(work));
  if (!f) throw std::runtime_error(state_path(work) + ": cannot read (expected the work folder of guard slurm rollout/evaluate)");
  try {
    return json::parse(f);
  } catch (const json::exception& e) {
    throw std::runtime_error(state_path(work) + ": not valid JSON (" + e.what() + ")");
  }
}

void make_work(const std::string& work) {
  guard_cli::require_output_dir(work, "--work");
  for (const char* d : {"jobs", "logs", "status", "shards", "partials"}) fs::create_directories(fs::path(work) / d);
}

std::string dependency(const std::string& kind, const std::vector<std::string>& ids) {
  std::string s;
  for (const auto& id : ids) s += (s.empty() ? "" : ",") + kind + ":" + id;
  return s;
}

// One array of the pipeline: its name (the status files' prefix), script and task count.
struct Stage {
  std::string name, script;
  int tasks = 0;
};

std::vector<Stage> stages_of(const json& state) {
  std::vector<Stage> out;
  for (const auto& s : state["stages"]) out.push_back({s["name"], s["script"], s["tasks"].get<int>()});
  return out;
}

std::string array_spec(int n, int max_parallel) {
  return "0-" + std::to_string(n - 1) + (max_parallel > 0 ? "%" + std::to_string(max_parallel) : "");
}

// Submits the given tasks of each stage (stage name -> --array spec; a stage not named runs
// nothing), each stage after the one before, then the final job after all of them; records the
// ids. `after_any`: arrays of an earlier submission still queued, which the stages after them
// and the final job must also wait for (stage name -> job ids).
void submit_pipeline(json& state, const std::map<std::string, std::string>& tasks,
                     const std::map<std::string, std::vector<std::string>>& after_any) {
  std::vector<std::string> ok, any;  // dependencies of the next submission
  for (const auto& st : stages_of(state)) {
    const auto it = tasks.find(st.name);
    if (it != tasks.end()) {
      std::vector<std::string> args = {"--array=" + it->second};
      std::string dep = dependency("afterok", ok);
      if (!any.empty()) dep += (dep.empty() ? "" : ",") + dependency("afterany", any);
      if (!dep.empty()) args.insert(args.end(), {"--dependency=" + dep, "--kill-on-invalid-dep=yes"});
      const std::string id = submit(args, st.script);
      state["array_jobs"][st.name] = id;
      state["history"].push_back({{"stage", st.name}, {"array_job", id}, {"tasks", it->second}, {"time", std::time(nullptr)}});
      ok.push_back(id);
    }
    const auto queued = after_any.find(st.name);
    if (queued != after_any.end()) any.insert(any.end(), queued->second.begin(), queued->second.end());
  }
  std::string dep = dependency("afterok", ok);
  if (!any.empty()) dep += (dep.empty() ? "" : ",") + dependency("afterany", any);
  std::vector<std::string> args;
  if (!dep.empty()) args = {"--dependency=" + dep, "--kill-on-invalid-dep=yes"};
  const std::string final_id = submit(args, state["scripts"]["final"]);
  state["history"].push_back({{"stage", "final"}, {"job", final_id}, {"time", std::time(nullptr)}});
  state["final_job"] = final_id;
}

// Writes the scripts and the state file; submits unless dry_run (then prints the scripts).
// `arrays`: (stage name, script text, tasks) in order.
void launch(json state, const std::vector<std::tuple<std::string, std::string, int>>& arrays,
            const std::string& final_name, const std::string& final_script, bool dry_run) {
  const std::string work = state["work"];
  state["stages"] = json::array();
  std::string printed;
  for (const auto& [name, text, tasks] : arrays) {
    if (tasks <= 0) continue;  // e.g. no variant units without GUARD
    const std::string path = work + "/jobs/" + name + ".sbatch";
    write_file(path, text, true);
    state["stages"].push_back({{"name", name}, {"script", path}, {"tasks", tasks}});
    printed += "# " + path + (printed.empty() ? "" : " (after the array before it: --dependency=afterok)") + "\n" + text + "\n";
  }
  const std::string f = work + "/jobs/" + final_name + ".sbatch";
  write_file(f, final_script, true);
  state["scripts"] = {{"final", f}};
  state["final_name"] = final_name;
  state["history"] = json::array();
  state["array_jobs"] = json::object();
  if (dry_run) {
    std::printf("%s# %s (after the arrays: --dependency=afterok)\n%s", printed.c_str(), f.c_str(), final_script.c_str());
    state["dry_run"] = true;
    guard_cli::write_text(state_path(work), state.dump(2) + "\n");
    return;
  }
  {  // a new submission: the status of an earlier one in this folder is stale
    std::error_code ec;
    for (const auto& e : fs::directory_iterator(fs::path(work) / "status", ec)) fs::remove(e.path(), ec);
  }
  const auto sb = SbatchOptions::from_json(state["sbatch"]);
  std::map<std::string, std::string> tasks;
  for (const auto& st : stages_of(state)) tasks[st.name] = array_spec(st.tasks, sb.max_parallel);
  submit_pipeline(state, tasks, {});
  guard_cli::write_text(state_path(work), state.dump(2) + "\n");
  std::string what;
  for (const auto& st : stages_of(state))
    what += (what.empty() ? "" : ", then ") + st.name + " array job " + state["array_jobs"][st.name].get<std::string>() +
            " (" + std::to_string(st.tasks) + " tasks)";
  std::printf("%s\n", state["array_jobs"][stages_of(state).front().name].get<std::string>().c_str());
  std::fprintf(stderr, "guard slurm: %s, then %s job %s; guard slurm status %s\n", what.c_str(), final_name.c_str(),
               state["final_job"].get<std::string>().c_str(), work.c_str());
}

// ---- rollout ----------------------------------------------------------------

struct RolloutOptions {
  std::string work;
  int shards = 2;
  bool dry_run = false;
  std::string evaluate;          // guard evaluate arguments run after the merge (one string)
  bool evaluate_fan_out = false; // the evaluation through guard slurm evaluate instead
  std::size_t configs_per_unit = 0;
  SbatchOptions sbatch;
  std::vector<std::string> args;  // guard rollout's arguments
};

void run_rollout(const RolloutOptions& o) {
  if (o.work.empty()) throw std::invalid_argument("--work: required (the folder for scripts, logs, status and shards)");
  const std::string out = flag_value(o.args, "--out");
  if (out.empty()) throw std::invalid_argument("guard rollout arguments: --out FILE is required (the merged file)");
  for (const char* f : {"--shard", "--resume"})
    if (has_flag(o.args, f)) throw std::invalid_argument(std::string("guard rollout arguments: ") + f + " is set by guard slurm rollout");
  const std::string work = absolute(o.work), guard = self_path(), merged = absolute(out);
  make_work(work);
  const auto args = without_flag(o.args, "--out");
  const std::string n = std::to_string(o.shards);
  std::ostringstream array_body;
  array_body << "  " << sh(guard) << " rollout " << join_sh(args) << " --shard \"$task/" << n << "\" --resume --out "
             << sh(work) << "/shards/shard-\"$task\".h5\n";
  std::ostringstream final_body;
  final_body << "  " << sh(guard) << " merge";
  for (int i = 0; i < o.shards; ++i) final_body << " " << sh(work + "/shards/shard-" + std::to_string(i) + ".h5");
  final_body << " --out " << sh(merged) << " || return $?\n";
  if (o.evaluate_fan_out) {
    std::vector<std::string> ev = {"slurm", "evaluate", "--work", work + "/evaluate"};
    if (o.configs_per_unit) ev.insert(ev.end(), {"--configs-per-unit", std::to_string(o.configs_per_unit)});
    for (const auto& a : o.sbatch.cli_args()) ev.push_back(a);
    final_body << "  " << sh(guard) << " " << join_sh(ev) << " -- --rollouts " << sh(merged) << " " << o.evaluate << "\n";
  } else if (!o.evaluate.empty()) {
    final_body << "  " << sh(guard) << " evaluate --rollouts " << sh(merged) << " " << o.evaluate << "\n";
  }
  json state = {{"kind", "rollout"},
                {"work", work},
                {"guard", guard},
                {"out", merged},
                {"command", args},
                {"evaluate", o.evaluate},
                {"sbatch", o.sbatch.to_json()}};
  launch(state,
         {{"rollout", job_script("rollout", work, o.sbatch, array_spec(o.shards, o.sbatch.max_parallel), array_body.str()),
           o.shards}},
         "merge", job_script("merge", work, o.sbatch, "", final_body.str()), o.dry_run);
}

// ---- evaluate ---------------------------------------------------------------

struct EvaluateOptions {
  std::string work;
  std::size_t configs_per_unit = 0;
  bool dry_run = false;
  SbatchOptions sbatch;
  std::vector<std::string> args;  // guard evaluate's arguments
};

void run_evaluate(const EvaluateOptions& o) {
  if (o.work.empty()) throw std::invalid_argument("--work: required (the folder for scripts, logs, status and partials)");
  if (flag_value(o.args, "--rollouts").empty())
    throw std::invalid_argument("guard evaluate arguments: --rollouts FILE is required");
  for (const char* f : {"--unit", "--variant-unit", "--partials", "--list-units", "--list-variant-units", "--configs-per-unit"})
    if (has_flag(o.args, f)) throw std::invalid_argument(std::string("guard evaluate arguments: ") + f + " is set by guard slurm evaluate");
  const std::string work = absolute(o.work), guard = self_path();
  make_work(work);
  auto args = o.args;
  args.insert(args.end(), {"--configs-per-unit", std::to_string(o.configs_per_unit)});
  // The numbers depend on libtorch's thread count: without --eval-threads every unit would take
  // its node's default (the node's cores), so fix it to the task's CPUs (and say so).
  if (!has_flag(o.args, "--eval-threads")) {
    const std::string threads = std::to_string(o.sbatch.cpus > 0 ? o.sbatch.cpus : 1);
    args.insert(args.end(), {"--eval-threads", threads});
    std::fprintf(stderr, "guard slurm evaluate: --eval-threads %s (the numbers depend on it; pass it to choose)\n",
                 threads.c_str());
  }
  // The units of these settings, counted by the command the jobs run (one parser of the flags).
  auto count = [&](const char* flag) {
    std::vector<std::string> cmd = {guard, "evaluate"};
    cmd.insert(cmd.end(), args.begin(), args.end());
    cmd.push_back(flag);
    const auto [rc, text] = capture(join_sh(cmd), false);
    const std::string last = trimmed(text).substr(trimmed(text).find_last_of('\n') + 1);
    if (rc != 0 || last.empty() || last.find_first_not_of("0123456789") != std::string::npos) {
      const auto [rc2, why] = capture(join_sh(cmd));
      throw std::runtime_error(std::string("slurm evaluate: counting the units (") + flag + ") failed: " + trimmed(why));
    }
    return std::stoi(last);
  };
  const int units = count("--list-units"), variants = count("--list-variant-units");
  const std::string partials = work + "/partials";
  std::ostringstream array_body, variant_body;
  array_body << "  " << sh(guard) << " evaluate " << join_sh(args) << " --unit \"$task\" --partials " << sh(partials)
             << "\n";
  variant_body << "  " << sh(guard) << " evaluate " << join_sh(args) << " --variant-unit \"$task\" --partials "
               << sh(partials) << "\n";
  std::ostringstream final_body;
  final_body << "  " << sh(guard) << " evaluate " << join_sh(args) << " --partials " << sh(partials) << "\n";
  json state = {{"kind", "evaluate"},
                {"work", work},
                {"guard", guard},
                {"out", absolute(flag_value(o.args, "--out").empty() ? "guard_eval" : flag_value(o.args, "--out"))},
                {"command", args},
                {"sbatch", o.sbatch.to_json()}};
  launch(state,
         {{"unit", job_script("unit", work, o.sbatch, array_spec(units, o.sbatch.max_parallel), array_body.str()), units},
          {"variant",
           variants > 0 ? job_script("variant", work, o.sbatch, array_spec(variants, o.sbatch.max_parallel), variant_body.str())
                        : std::string(),
           variants}},
         "report", job_script("report", work, o.sbatch, "", final_body.str()), o.dry_run);
}

// ---- status / resubmit --------------------------------------------------------

// A state in which a job may still run.
bool still_queued_state(const std::string& s) {
  for (const char* q : {"PENDING", "RUNNING", "CONFIGURING", "COMPLETING", "SUSPENDED", "REQUEUED", "REQUEUE_HOLD",
                        "REQUEUE_FED", "RESIZING", "SIGNALING", "STAGE_OUT"})
    if (s == q) return true;
  return false;
}

// Array task states Slurm still holds: task index -> state (PENDING, RUNNING, ...).
std::map<int, std::string> queued_tasks(const std::vector<std::string>& array_ids) {
  std::map<int, std::string> out;
  if (array_ids.empty()) return out;
  std::string ids;
  for (const auto& id : array_ids) ids += (ids.empty() ? "" : ",") + id;
  const auto [rc, text] = capture("squeue -h -r -o '%i %T' -j " + ids);
  if (rc != 0) return out;  // ids Slurm no longer knows: nothing queued
  std::istringstream in(text);
  std::string id, state;
  while (in >> id >> state) {
    if (!still_queued_state(state)) continue;  // squeue -j also lists jobs that ended a moment ago
    const auto us = id.find('_');
    if (us == std::string::npos) continue;
    try {
      out[std::stoi(id.substr(us + 1))] = state;
    } catch (const std::exception&) {
    }
  }
  return out;
}

// "pending (Dependency)", "running", or "" once it has ended (or Slurm forgot it).
std::string job_state(const std::string& id) {
  if (id.empty()) return "";
  const auto [rc, text] = capture("squeue -h -o '%T %r' -j " + id);
  std::istringstream in(rc == 0 ? text : "");
  std::string state, reason;
  in >> state >> reason;
  if (!still_queued_state(state)) return "";
  std::transform(state.begin(), state.end(), state.begin(), [](unsigned char c) { return std::tolower(c); });
  return reason.empty() || reason == "None" ? state : state + " (" + reason + ")";
}

std::string read_word(const fs::path& p) {
  std::ifstream f(p);
  std::string w;
  f >> w;
  return w;
}

struct TaskStatus {
  std::string stage;
  int index = 0;
  std::string state;  // pending | running | done | failed | cancelled | lost | not started
  int exit_code = -1;
  long long episodes = -1, expected = -1;  // rollout shards
};

// Complete episodes in a shard and how many it should hold (-1 when unreadable).
std::pair<long long, long long> shard_episodes(const std::string& path) {
  if (!fs::exists(path)) return {0, -1};
  try {
    auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadOnly);
    auto data = f.open_group("data");
    const long long n = static_cast<long long>(guard::io::list_records(data, "ep_").size());
    const long long total = f.attr_int64("episodes_per_task") * f.attr_int64("n_tasks");
    const long long count = f.attr_int64("shard_count"), index = f.attr_int64("shard_index");
    const long long expected = count > 0 ? total / count + (index < total % count ? 1 : 0) : total;
    return {n, expected};
  } catch (const std::exception&) {
    return {-1, -1};  // being written (held by its writer) or torn
  }
}

// The array jobs ever submitted for a stage (resubmissions included).
std::vector<std::string> stage_arrays(const json& state, const std::string& stage) {
  std::vector<std::string> ids;
  for (const auto& h : state["history"])
    if (h.value("stage", "") == stage) ids.push_back(h["array_job"]);
  return ids;
}

// Every task of every stage: queued (Slurm's state), else what its status files say.
std::vector<TaskStatus> task_statuses(const json& state) {
  const std::string work = state["work"], kind = state["kind"];
  std::vector<TaskStatus> out;
  for (const auto& st : stages_of(state)) {
    const auto queued = queued_tasks(stage_arrays(state, st.name));
    for (int i = 0; i < st.tasks; ++i) {
      TaskStatus t;
      t.stage = st.name;
      t.index = i;
      const fs::path base = fs::path(work) / "status" / (st.name + "-" + std::to_string(i));
      const std::string exit_text = read_word(base.string() + ".exit");
      if (queued.count(i)) {
        std::string s = queued.at(i);
        std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
        t.state = s;
      } else if (!exit_text.empty()) {
        t.exit_code = std::atoi(exit_text.c_str());
        t.state = t.exit_code == 0 ? "done" : t.exit_code == 143 ? "cancelled" : "failed";
      } else if (fs::exists(base.string() + ".started")) {
        t.state = "lost";  // started, no exit recorded, not in the queue: killed
      } else {
        t.state = "not started";
      }
      if (kind == "rollout") {
        const auto [n, expected] = shard_episodes(work + "/shards/shard-" + std::to_string(i) + ".h5");
        t.episodes = n;
        t.expected = expected;
      } else if (t.state != "running" &&
                 fs::exists(fs::path(work) / "partials" / (st.name + "-" + std::to_string(i) + ".json"))) {
        t.state = "done";  // its result is there (written whole, then renamed)
      }
      out.push_back(t);
    }
  }
  return out;
}

bool needs_rerun(const TaskStatus& t) {
  return t.state == "failed" || t.state == "cancelled" || t.state == "lost" || t.state == "not started";
}

// A work folder, or a job id whose --comment names one.
std::string work_of(const std::string& what) {
  if (fs::is_directory(what)) return absolute(what);
  if (!what.empty() && what.find_first_not_of("0123456789_") == std::string::npos) {
    // the controller keeps ended jobs for MinJobAge; their comment names the work folder
    const auto [rc, text] = capture("scontrol show job " + what.substr(0, what.find('_')));
    const auto at = text.find("Comment=guard:");
    if (rc == 0 && at != std::string::npos) {
      const auto start = at + std::string("Comment=guard:").size();
      return text.substr(start, text.find_first_of(" \n", start) - start);
    }
    throw std::invalid_argument(what + ": Slurm does not know this job (any more): give its work folder instead");
  }
  throw std::invalid_argument(what + ": not a work folder of guard slurm (no such folder) nor a job id");
}

json submitted_state(const std::string& work) {
  json state = read_state(work);
  if (state.value("dry_run", false)) throw std::invalid_argument(work + ": a --dry-run (nothing was submitted)");
  if (!state.contains("stages")) throw std::invalid_argument(state_path(work) + ": field stages: missing (expected guard slurm's state file)");
  return state;
}

void run_status(const std::string& what, bool as_json) {
  const std::string work = work_of(what);
  const json state = submitted_state(work);
  const bool rollout = state["kind"] == "rollout";
  const auto tasks = task_statuses(state);
  std::map<std::string, std::map<std::string, int>> counts;  // stage -> state -> tasks
  long long episodes = 0, expected = 0;
  int to_redo = 0;
  bool any_queued = false;
  for (const auto& t : tasks) {
    ++counts[t.stage][t.state];
    if (t.episodes > 0) episodes += t.episodes;
    if (t.expected > 0) expected += t.expected;
    to_redo += needs_rerun(t) ? 1 : 0;
    any_queued = any_queued || (!needs_rerun(t) && t.state != "done");
  }
  const std::string final_id = state.value("final_job", "");
  const std::string final_name = state.value("final_name", rollout ? "merge" : "report");
  std::string final_state = job_state(final_id);
  const std::string final_exit = read_word(fs::path(work) / "status" / (final_name + "-0.exit"));
  if (final_state.empty()) final_state = final_exit.empty() ? "not run" : final_exit == "0" ? "done" : "failed (exit " + final_exit + ")";
  if (as_json) {
    json j = {{"work", work},           {"kind", state["kind"]},       {"array_jobs", state["array_jobs"]},
              {"final_job", final_id},  {"final_state", final_state}, {"counts", counts},
              {"tasks", json::array()}};
    for (const auto& t : tasks) {
      json e = {{"stage", t.stage}, {"index", t.index}, {"state", t.state}, {"exit_code", t.exit_code}};
      if (rollout) e["episodes"] = t.episodes, e["expected"] = t.expected;
      j["tasks"].push_back(e);
    }
    if (rollout) j["episodes"] = episodes, j["expected"] = expected;
    std::printf("%s\n", j.dump(2).c_str());
    return;
  }
  std::printf("%s: %s\n", work.c_str(), state["kind"].get<std::string>().c_str());
  for (const auto& st : stages_of(state)) {
    std::string summary;
    for (const auto& [s, n] : counts[st.name]) summary += (summary.empty() ? "" : ", ") + std::to_string(n) + " " + s;
    std::printf("  %s array job %s: %d tasks: %s\n", st.name.c_str(), state["array_jobs"].value(st.name, "?").c_str(),
                st.tasks, summary.c_str());
  }
  if (rollout) std::printf("  episodes written: %lld of %lld\n", episodes, expected);
  for (const auto& t : tasks)
    if (t.state != "done" || (t.expected >= 0 && t.episodes != t.expected)) {
      std::printf("  %s task %d: %s", t.stage.c_str(), t.index, t.state.c_str());
      if (t.exit_code > 0) std::printf(" (exit %d)", t.exit_code);
      if (t.episodes >= 0 && t.expected >= 0) std::printf(", %lld of %lld episodes", t.episodes, t.expected);
      if (t.episodes < 0 && rollout) std::printf(", shard busy or unreadable");
      std::printf("\n");
    }
  std::printf("  %s job %s: %s\n", final_name.c_str(), final_id.c_str(), final_state.c_str());
  if (to_redo > 0 && !any_queued)
    std::printf("  %d tasks to run again: guard slurm resubmit %s\n", to_redo, work.c_str());
}

void run_resubmit(const std::string& what, bool dry_run) {
  const std::string work = work_of(what);
  json state = submitted_state(work);
  const auto tasks = task_statuses(state);
  std::map<std::string, std::string> redo;  // stage -> task list
  std::map<std::string, bool> queued;       // stage -> some task still queued
  for (const auto& t : tasks) {
    if (needs_rerun(t)) redo[t.stage] += (redo[t.stage].empty() ? "" : ",") + std::to_string(t.index);
    else if (t.state != "done") queued[t.stage] = true;
  }
  if (redo.empty()) {
    std::fprintf(stderr, "guard slurm resubmit: nothing to resubmit (%zu tasks done or queued)\n", tasks.size());
    return;
  }
  for (const auto& [stage, list] : redo)
    std::fprintf(stderr, "guard slurm resubmit: %s tasks %s again (each resumes where it stopped)%s\n", stage.c_str(),
                 list.c_str(), dry_run ? " [dry run]" : "");
  if (dry_run) return;
  // The old final job waits on arrays that can no longer end well: replace it.
  const std::string old_final = state.value("final_job", "");
  if (!job_state(old_final).empty()) capture("scancel " + old_final);
  std::map<std::string, std::vector<std::string>> after_any;  // arrays with tasks still queued
  for (const auto& [stage, yes] : queued)
    if (yes)
      for (const auto& id : stage_arrays(state, stage))
        if (!queued_tasks({id}).empty()) after_any[stage].push_back(id);
  const auto sb = SbatchOptions::from_json(state["sbatch"]);
  if (sb.max_parallel > 0)
    for (auto& [stage, list] : redo) list += "%" + std::to_string(sb.max_parallel);
  submit_pipeline(state, redo, after_any);
  guard_cli::write_text(state_path(work), state.dump(2) + "\n");
  std::string ids;
  for (const auto& [stage, list] : redo) ids += (ids.empty() ? "" : ", ") + stage + " " + state["array_jobs"][stage].get<std::string>();
  std::printf("%s\n", state["array_jobs"][redo.begin()->first].get<std::string>().c_str());
  std::fprintf(stderr, "guard slurm resubmit: %s, then job %s\n", ids.c_str(), state["final_job"].get<std::string>().c_str());
}

void setup(CLI::App& root) {
  auto* group = root.add_subcommand("slurm", "Run rollouts and the evaluation's search as Slurm job arrays (docs/scale-out.md)");
  group->require_subcommand(1);

  auto ro = std::make_shared<RolloutOptions>();
  auto* r = group->add_subcommand(
      "rollout", "An array of rollout shards (guard rollout --shard i/N --resume), then a job that merges them [and evaluates]");
  r->add_option("--work", ro->work, "Work folder (scripts, logs, status, shards)")->required();
  r->add_option("--shards", ro->shards, "Array tasks, one shard each")->check(guard_cli::Positive);
  r->add_flag("--dry-run", ro->dry_run, "Write and print the job scripts; submit nothing");
  r->add_option("--evaluate", ro->evaluate, "guard evaluate arguments (one string) run on the merged file after the merge");
  r->add_flag("--evaluate-fan-out", ro->evaluate_fan_out,
              "After the merge, submit the evaluation as guard slurm evaluate (--work WORK/evaluate) instead");
  r->add_option("--configs-per-unit", ro->configs_per_unit, "With --evaluate-fan-out: configurations per search unit");
  ro->sbatch.add_to(r);
  r->add_option("args", ro->args, "-- then guard rollout's arguments (with --out FILE: the merged file)")->required();
  r->callback([ro] { run_rollout(*ro); });

  auto eo = std::make_shared<EvaluateOptions>();
  auto* e = group->add_subcommand(
      "evaluate", "The evaluation's search as an array (guard evaluate --unit K), then a job that merges and reports");
  e->add_option("--work", eo->work, "Work folder (scripts, logs, status, partials)")->required();
  e->add_option("--configs-per-unit", eo->configs_per_unit,
                "Configurations of one method's search on one split per array task (0: the whole search)");
  e->add_flag("--dry-run", eo->dry_run, "Write and print the job scripts; submit nothing");
  eo->sbatch.add_to(e);
  e->add_option("args", eo->args, "-- then guard evaluate's arguments (--rollouts FILE --out DIR ...)")->required();
  e->callback([eo] { run_evaluate(*eo); });

  auto what = std::make_shared<std::string>();
  auto as_json = std::make_shared<bool>(false);
  auto* s = group->add_subcommand("status", "Array tasks done / running / failed, episodes written, the final job");
  s->add_option("work", *what, "Work folder (or a job id of it)")->required();
  s->add_flag("--json", *as_json, "Print JSON");
  s->callback([what, as_json] { run_status(*what, *as_json); });

  auto rwhat = std::make_shared<std::string>();
  auto rdry = std::make_shared<bool>(false);
  auto* rs = group->add_subcommand(
      "resubmit", "Run failed, cancelled or lost array tasks again (--resume: no episode lost or repeated) and the final job");
  rs->add_option("work", *rwhat, "Work folder (or a job id of it)")->required();
  rs->add_flag("--dry-run", *rdry, "Say what would be resubmitted");
  rs->callback([rwhat, rdry] { run_resubmit(*rwhat, *rdry); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
