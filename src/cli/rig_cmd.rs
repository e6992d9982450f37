use std::path::PathBuf;

use clap::Subcommand;
use nexo::calib::{nuscenes, resolve_rig, rig_to_toml, ros, Rig};

#[derive(Subcommand, Debug)]
pub enum RigCommand {
    /// Validate a rig and print its cameras.
    Show {
        /// Shipped rig name or rig TOML file.
        rig: String,
    },
    /// Import from nuScenes calibrated_sensor.json + sensor.json.
    ImportNuscenes {
        #[arg(long)]
        calibrated_sensor: PathBuf,
        #[arg(long)]
        sensor: PathBuf,
        #[arg(long, default_value_t = 1600)]
        width: u32,
        #[arg(long, default_value_t = 900)]
        height: u32,
        /// Output rig TOML (stdout if absent).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Import from ROS CameraInfo YAML files, each with a geometry_msgs/Transform YAML
    /// (camera optical frame → ego): `--camera info.yaml:extrinsic.yaml`, repeated.
    ImportRos {
        #[arg(long = "camera", required = true)]
        cameras: Vec<String>,
        /// The images are rectified upstream (`image_rect`): take P and no distortion.
        /// Without it the calibration is for raw images: K, `distortion_model` and D.
        #[arg(long)]
        rectified: bool,
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn read(p: &std::path::Path) -> Result<String, String> {
    std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))
}

fn emit(rig: &Rig, out: Option<PathBuf>) -> Result<(), String> {
    let text = rig_to_toml(rig);
    match out {
        Some(p) => std::fs::write(&p, text).map_err(|e| format!("{}: {e}", p.display())),
        None => {
            print!("{text}");
            Ok(())
        }
    }
}

pub fn run(c: RigCommand) -> Result<(), String> {
    match c {
        RigCommand::Show { rig } => {
            let rig = resolve_rig(&rig).map_err(|e| e.to_string())?;
            println!("{} cameras", rig.len());
            for cam in &rig.cameras {
                println!(
                    "  {:<18} {}x{}  f {:.1}/{:.1}  c {:.1}/{:.1}  yaw {:7.2}°  pitch {:5.2}°  hfov {:5.1}°  t [{:.2}, {:.2}, {:.2}]",
                    cam.name,
                    cam.width,
                    cam.height,
                    cam.fx,
                    cam.fy,
                    cam.cx,
                    cam.cy,
                    cam.yaw().to_degrees(),
                    cam.pitch().to_degrees(),
                    cam.hfov().to_degrees(),
                    cam.translation.x,
                    cam.translation.y,
                    cam.translation.z
                );
                let lens = &cam.lens;
                println!(
                    "  {:<18} lens {}{}  (field of view to {:.1}° off the axis; depth as {})",
                    "",
                    lens.model().name(),
                    if lens.coefficients().is_empty() {
                        String::new()
                    } else {
                        format!(" {:?}", lens.coefficients())
                    },
                    lens.max_angle().to_degrees().min(180.0),
                    if cam.depth_is_range() { "range" } else { "z" }
                );
            }
            println!("adjacent pairs: {:?}", rig.adjacent_pairs());
            Ok(())
        }
        RigCommand::ImportNuscenes {
            calibrated_sensor,
            sensor,
            width,
            height,
            out,
        } => {
            let rig = nuscenes::import_nuscenes(
                &read(&calibrated_sensor)?,
                &read(&sensor)?,
                width,
                height,
            )
            .map_err(|e| e.to_string())?;
            emit(&rig, out)
        }
        RigCommand::ImportRos {
            cameras,
            rectified,
            out,
        } => {
            let images = if rectified {
                ros::RosImages::Rectified
            } else {
                ros::RosImages::Raw
            };
            let mut cams = Vec::new();
            for spec in cameras {
                let (info, ext) = spec.split_once(':').ok_or_else(|| {
                    format!("--camera {spec:?}: expected INFO.yaml:EXTRINSIC.yaml")
                })?;
                cams.push(
                    ros::import_ros(&read(info.as_ref())?, &read(ext.as_ref())?, None, images)
                        .map_err(|e| e.to_string())?,
                );
            }
            emit(&Rig::new(cams).map_err(|e| e.to_string())?, out)
        }
    }
}
