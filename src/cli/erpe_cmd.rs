use std::path::PathBuf;

use clap::Args;
use nexo::calib::resolve_rig;
use nexo::erpe::{angles, PatchGrid};

#[derive(Args, Debug)]
pub struct ErpeArgs {
    /// Shipped rig name (nuscenes, ddad, waymo5) or rig TOML file.
    #[arg(long, default_value = "nuscenes")]
    rig: String,
    /// Network input size WxH.
    #[arg(long, default_value = "288x160")]
    input_size: String,
    /// Patch size P (W and H must be multiples).
    #[arg(long, default_value_t = 16)]
    patch: u32,
    /// Output .npy: float32 [V, N, 2] of (θ, φ) in radians, patches row-major.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: ErpeArgs) -> Result<(), String> {
    let rig = resolve_rig(&a.rig).map_err(|e| e.to_string())?;
    let (w, h) = nexo::parse_size(&a.input_size)?;
    let grid = PatchGrid::new(w, h, a.patch).map_err(|e| e.to_string())?;
    let t0 = std::time::Instant::now();
    let table = angles(&rig, &grid);
    let dt = t0.elapsed();
    nexo::npy::save(&a.out, &[rig.len(), grid.len(), 2], &table)
        .map_err(|e| format!("{}: {e}", a.out.display()))?;
    println!(
        "wrote {} [{} cameras × {} patches × 2] (θ, φ) in {:.3} ms",
        a.out.display(),
        rig.len(),
        grid.len(),
        dt.as_secs_f64() * 1e3
    );
    for (v, cam) in rig.cameras.iter().enumerate() {
        let c = grid.len() / 2 + grid.cols() / 2;
        let i = (v * grid.len() + c) * 2;
        println!(
            "  {:<16} yaw {:7.2}°  centre patch θ {:7.2}° φ {:6.2}°",
            cam.name,
            cam.yaw().to_degrees(),
            table[i].to_degrees(),
            table[i + 1].to_degrees()
        );
    }
    Ok(())
}
