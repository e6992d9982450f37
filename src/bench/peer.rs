//! onnxruntime as the side-by-side peer: a Python subprocess (PyPI's `onnxruntime` and
//! `numpy`: `pip install onnxruntime numpy`) running the same ONNX file on the same input
//! tensors with the same thread count, driven in blocks interleaved with nexo's frames so
//! that both see the same machine state.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

const SCRIPT: &str = include_str!("ort_peer.py");

/// The Python interpreter to use: `$NEXO_PYTHON`, else `python3`.
pub fn python() -> String {
    std::env::var("NEXO_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Whether onnxruntime can be imported, with its version; the error says why not.
pub fn available() -> Result<String, String> {
    let out = Command::new(python())
        .args([
            "-c",
            "import onnxruntime, numpy; print(onnxruntime.__version__)",
        ])
        .output()
        .map_err(|e| format!("{} not runnable: {e}", python()))?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
    } else {
        Err(format!(
            "onnxruntime is not installed for {} (pip install onnxruntime numpy)",
            python()
        ))
    }
}

pub struct OrtPeer {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    pub providers: String,
    dir: PathBuf,
}

impl OrtPeer {
    /// Writes `inputs` as .npy into a fresh directory and starts the peer on `model`.
    pub fn start(
        model: &Path,
        inputs: &[(&str, Vec<usize>, Vec<f32>)],
        threads: usize,
    ) -> Result<OrtPeer, String> {
        let dir = std::env::temp_dir().join(format!("nexo-ort-peer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
        for (name, shape, data) in inputs {
            crate::npy::save(&dir.join(format!("{name}.npy")), shape, data)
                .map_err(|e| e.to_string())?;
        }
        let script = dir.join("ort_peer.py");
        std::fs::write(&script, SCRIPT).map_err(|e| e.to_string())?;
        let mut child = Command::new(python())
            .arg("-u")
            .arg(&script)
            .arg(model)
            .arg(&dir)
            .arg(threads.to_string())
            .env("OMP_NUM_THREADS", threads.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| format!("starting the onnxruntime peer: {e}"))?;
        let stdin = child.stdin.take().ok_or("no stdin")?;
        let mut stdout = BufReader::new(child.stdout.take().ok_or("no stdout")?);
        let mut line = String::new();
        stdout.read_line(&mut line).map_err(|e| e.to_string())?;
        let providers = line
            .strip_prefix("ready ")
            .ok_or_else(|| format!("onnxruntime peer failed to start: {line:?}"))?
            .trim()
            .to_string();
        Ok(OrtPeer {
            child,
            stdin,
            stdout,
            providers,
            dir,
        })
    }

    /// Runs the model `n` times; returns nanoseconds per run.
    pub fn run(&mut self, n: usize) -> Result<Vec<u64>, String> {
        writeln!(self.stdin, "{n}").map_err(|e| e.to_string())?;
        let mut line = String::new();
        self.stdout
            .read_line(&mut line)
            .map_err(|e| e.to_string())?;
        serde_json::from_str(&line).map_err(|e| format!("peer answered {line:?}: {e}"))
    }

    /// Saves one run's outputs to `<prefix>_depth.npy` / `<prefix>_confidence.npy`.
    pub fn save_outputs(&mut self, prefix: &Path) -> Result<(), String> {
        writeln!(self.stdin, "outputs {}", prefix.display()).map_err(|e| e.to_string())?;
        let mut line = String::new();
        self.stdout
            .read_line(&mut line)
            .map_err(|e| e.to_string())?;
        if line.trim() == "saved" {
            Ok(())
        } else {
            Err(format!("peer answered {line:?}"))
        }
    }
}

impl Drop for OrtPeer {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit");
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
