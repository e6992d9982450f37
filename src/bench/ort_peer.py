# onnxruntime peer for `nexo bench`: runs the same ONNX file on the same input tensors
# (written by nexo as .npy) with the same intra-op thread count, on request, and reports
# the time of each run in nanoseconds. Protocol on stdin/stdout, one line each:
#   -> "ready <providers>"      after loading and two warm-up runs
#   <- "N"                      run N times
#   -> "[t1, t2, ...]"          ns per run
#   <- "outputs PATH"           save the outputs of one run as PATH_depth.npy / _confidence.npy
#   <- "quit"
import json
import sys
import time

import numpy as np
import onnxruntime as ort

model, inputs_dir, threads = sys.argv[1], sys.argv[2], int(sys.argv[3])
so = ort.SessionOptions()
so.intra_op_num_threads = threads
so.inter_op_num_threads = 1
so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
# onnxruntime's intra-op workers spin for new work after a run (its default). Between its
# blocks of runs that spinning would land on the cores nexo is being timed on. Spin within
# a run (onnxruntime's own speed), stop when it returns.
so.add_session_config_entry("session.force_spinning_stop", "1")
sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
feeds = {i.name: np.load(f"{inputs_dir}/{i.name}.npy") for i in sess.get_inputs()}
for _ in range(2):
    sess.run(None, feeds)
print("ready", ",".join(sess.get_providers()), ort.__version__, flush=True)
for line in sys.stdin:
    line = line.strip()
    if line == "quit":
        break
    if line.startswith("outputs "):
        path = line.split(" ", 1)[1]
        outs = sess.run(None, feeds)
        for o, v in zip(sess.get_outputs(), outs):
            np.save(f"{path}_{o.name}.npy", v)
        print("saved", flush=True)
        continue
    times = []
    for _ in range(int(line)):
        t = time.perf_counter_ns()
        sess.run(None, feeds)
        times.append(time.perf_counter_ns() - t)
    print(json.dumps(times), flush=True)
