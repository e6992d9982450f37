#!/usr/bin/env bash
# The speed goals of README's bench tables, measured on this host: each figure is a ratio
# taken within one `nexo bench` run (both sides side by side), each row run ROUNDS times with
# the rows alternated, so that a change of the host's speed moves every row alike. Prints a
# markdown table that names the host (CPU model, family and model numbers, ISA, the kernel
# paths chosen). The onnxruntime rows need python3 with onnxruntime (`pip install
# onnxruntime`); without it they read "peer skipped".
#
# usage: ci/bench-goals.sh [--avx2-too] [ROUNDS [FRAMES]]     (defaults: 2 rounds, 100 frames)
#   --avx2-too  on an AVX-512 host, also every row with nexo's AVX2 kernels (NEXO_AVX512=0:
#               what an AVX2-only host selects, on this host's cores)
set -euo pipefail
cd "$(dirname "$0")/.."
avx2_too=0
if [ "${1:-}" = "--avx2-too" ]; then
  avx2_too=1
  shift
fi
rounds=${1:-2}
frames=${2:-100}
cargo build --release --quiet
nexo=./target/release/nexo
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

rows=(
  "f32_1t|--frames $frames"
  "f32_2t|--threads 2 --vs-threads 1 --frames $frames"
  "int8_vs_f32|--model int8 --vs-model f32 --no-peer --frames $frames"
  "int8_1t|--model int8 --frames $frames"
)
variants=("native|")
if [ "$avx2_too" = 1 ]; then
  variants+=("avx2|NEXO_AVX512=0")
fi
for r in $(seq "$rounds"); do
  for v in "${variants[@]}"; do
    for row in "${rows[@]}"; do
      name=${row%%|*}
      # shellcheck disable=SC2086 # the row's arguments are words
      if ! env ${v#*|} "$nexo" bench ${row#*|} --json >"$out/${v%%|*}.$name.$r.json" 2>"$out/err"; then
        echo "nexo bench ${row#*|} failed:" >&2
        tail -5 "$out/err" >&2
        exit 1
      fi
    done
  done
done

python3 - "$out" "$rounds" <<'EOF'
import glob, json, os, sys

out, rounds = sys.argv[1], int(sys.argv[2])
runs = {}
for p in sorted(glob.glob(os.path.join(out, "*.json"))):
    variant, name, _r, _ = os.path.basename(p).split(".")
    runs.setdefault((variant, name), []).append(json.load(open(p)))

first = next(iter(runs.values()))[0]
h = first["host"]
print(f"Host: **{h['cpu_model']} ({h.get('cpu_family', 'unknown')})**, {len(h['cores'])} cores "
      f"allowed, ISA {', '.join(h['isa'])}; {rounds} round(s), {first['frames']} frames a run.")
print()

def fmt(vals):
    return ", ".join("n/a" if v is None else f"{v:.3f}" for v in vals)

def row(label, vals, goal, ok):
    known = [v for v in vals if v is not None]
    if not known:
        print(f"| {label} | peer skipped | {goal} | |")
        return
    met = sum(1 for v in known if ok(v))
    print(f"| {label} | {fmt(vals)} | {goal} | met in {met} of {len(known)} |")

for variant in sorted({v for v, _ in runs}, key=lambda v: v != "native"):
    get = lambda name, key: [j.get(key) for j in runs.get((variant, name), [])]
    f32 = runs[(variant, "f32_1t")][0]
    int8 = runs[(variant, "int8_1t")][0]
    print(f"Kernels ({variant}): f32 `{f32['kernel_path']}`, attention `{f32['attention_kernel']}`; "
          f"int8 `{int8['int8_kernel']}` ({int8['int8_linears']} linears on integer kernels), "
          f"attention products `{int8['bf16_attention_kernel']}`.")
    print()
    print("| same run, same host | values | goal | |")
    print("|---|---|---|---|")
    row("`vs_onnxruntime_p50`, f32, 1 thread", get("f32_1t", "vs_onnxruntime_p50"), "≤ 0.8", lambda v: v <= 0.8)
    row("roofline fraction, f32, 1 thread", get("f32_1t", "roofline_fraction"), "≥ 0.6", lambda v: v >= 0.6)
    row("`threads_speedup_inference_p50`, f32, 2 threads over 1", get("f32_2t", "threads_speedup_inference_p50"), "≥ 1.6", lambda v: v >= 1.6)
    row("`vs_onnxruntime_p50`, f32, 2 threads", get("f32_2t", "vs_onnxruntime_p50"), "≤ 0.8", lambda v: v <= 0.8)
    row("int8 over f32, inference p50, 1 thread", get("int8_vs_f32", "vs_model_ratio_inference_p50"), "≤ 0.7", lambda v: v <= 0.7)
    row("`vs_onnxruntime_p50`, int8 on the int8 file, 1 thread", get("int8_1t", "vs_onnxruntime_p50"), "≤ 0.6", lambda v: v <= 0.6)
    every = [j for (v, _), js in runs.items() if v == variant for j in js]
    worst = lambda key: max(j.get(key, 0.0) for j in every)
    print(f"| allocations, system-allocator calls, minor page faults per frame (worst run) | "
          f"{worst('allocs_per_frame'):g}, {worst('system_allocs_per_frame'):g}, "
          f"{worst('minor_faults_per_frame'):g} | 0 | |")
    p50 = lambda name: ", ".join(f"{j['p50_ms']:.1f}" for j in runs[(variant, name)])
    print()
    print(f"Inference p50 in those runs (ms): f32 1 thread {p50('f32_1t')}; f32 2 threads "
          f"{p50('f32_2t')}; int8 1 thread {p50('int8_1t')}.")
    steal = lambda name: ", ".join("n/a" if j.get("host_steal_fraction") is None
                                   else f"{100 * j['host_steal_fraction']:.1f} %"
                                   for j in runs[(variant, name)])
    print(f"Host steal time over those runs: f32 1 thread {steal('f32_1t')}; f32 2 threads "
          f"{steal('f32_2t')}; int8 over f32 {steal('int8_vs_f32')}.")
    print()
EOF
