use clap::{Parser, Subcommand};

mod bench_cmd;
mod erpe_cmd;
mod eval_cmd;
mod gate_cmd;
mod infer_cmd;
mod prompts_cmd;
mod recording_cmd;
mod rig_cmd;
mod sidecar_cmd;
mod soak_cmd;
mod synth_cmd;
mod transport_cmd;

/// callgrind's collection switch for instruction counts: on inside `Runtime::infer`, off
/// outside. The exact name, not a pattern: entering a function whose name matches toggles
/// collection, so `*Runtime*infer*` also matched the closures inside `infer` (the
/// preprocessing's task on the worker pool) and switched collection *off* for them.
const CALLGRIND_TOGGLE: &str = "--toggle-collect=nexo::runtime::Runtime::infer";

/// nexo — surround-view metric depth runtime (SurroundNEXO on tract).
#[derive(Parser, Debug)]
#[command(name = "nexo", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Render a synthetic surround dataset (images, depth, LiDAR, anchors) for a rig, or a
    /// synthetic drive as a ROS 2 recording (--format mcap).
    Synth(synth_cmd::SynthArgs),
    /// Write the ERPE angle table (θ, φ) [V, N, 2] of a rig as .npy.
    Erpe(erpe_cmd::ErpeArgs),
    /// Run the runtime on synthetic frames (latency percentiles, depth PNGs) or on a ROS 2
    /// recording (--mcap IN --out OUT: depth as REP 118 images).
    Infer(infer_cmd::InferArgs),
    /// Evaluate depth accuracy, cross-view consistency and 3-D reconstruction on a dataset
    /// (nexo synth or nuScenes format), beside the IDW baseline and optionally a second model.
    Eval(eval_cmd::EvalArgs),
    /// Write the anchors of sparse prompts (LiDAR beam subsets, random pixels, as `nexo eval
    /// --prompt` gives them) into a nexo synth dataset, beside its own: for training on the
    /// prompts' patterns.
    Prompts(prompts_cmd::PromptsArgs),
    /// Latency per stage and end to end, allocations, page faults, onnxruntime side by
    /// side, roofline, instruction counts.
    Bench(bench_cmd::BenchArgs),
    /// Instruction-count regression gate (callgrind) against a committed baseline.
    Gate(gate_cmd::GateArgs),
    /// Run as a shared-memory sidecar (iceoryx2): frames in, depth out.
    Sidecar(sidecar_cmd::SidecarArgs),
    /// Transport cost of a full frame and its depth between two processes: iceoryx2
    /// against a Unix domain socket, side by side.
    Transport(transport_cmd::TransportArgs),
    /// Start a sidecar and a synthetic camera publisher; print throughput and latency.
    Demo(sidecar_cmd::DemoArgs),
    /// Soak a sidecar process: many frames, calibration swaps, publisher restarts; report
    /// resident memory, /dev/shm, loop allocations and unanswered frames.
    Soak(soak_cmd::SoakArgs),
    /// (internal) Publish synthetic frames to a sidecar and collect depth.
    #[command(hide = true)]
    Publish(sidecar_cmd::PublishArgs),
    /// (internal) Run frames for instruction counting under callgrind.
    #[command(hide = true)]
    Frames(bench_cmd::FramesArgs),
    /// Show, import and convert rig calibrations.
    #[command(subcommand)]
    Rig(rig_cmd::RigCommand),
}

pub fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Synth(a) => synth_cmd::run(a),
        Command::Erpe(a) => erpe_cmd::run(a),
        Command::Prompts(a) => prompts_cmd::run(a),
        Command::Rig(c) => rig_cmd::run(c),
        Command::Infer(a) => infer_cmd::run(a),
        Command::Eval(a) => eval_cmd::run(a),
        Command::Bench(a) => bench_cmd::run(a),
        Command::Gate(a) => gate_cmd::run(a),
        Command::Sidecar(a) => sidecar_cmd::run_sidecar(a),
        Command::Transport(a) => transport_cmd::run(a),
        Command::Demo(a) => sidecar_cmd::run_demo(a),
        Command::Soak(a) => soak_cmd::soak_cmd(a),
        Command::Publish(a) => sidecar_cmd::publish_cmd(a),
        Command::Frames(a) => bench_cmd::run_frames(a),
    }
}
