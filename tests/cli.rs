//! The `nexo` binary: synth and erpe on shipped rigs, and refusal of bad input.

use std::process::Command;

fn nexo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nexo"))
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("nexo-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn synth_writes_a_documented_dataset() {
    let out = tmp("synth");
    let st = nexo()
        .args([
            "synth", "--rig", "nuscenes", "--frames", "2", "--seed", "3", "--size", "96x48",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["format"], "nexo-synth/1");
    assert_eq!(m["frame_list"].as_array().unwrap().len(), 2);
    assert!(out.join("contact_sheet.png").exists());
    let f = out.join("frames/000001");
    let (shape, depth) = nexo::npy::load::<f32>(&f.join("CAM_FRONT.depth.npy")).unwrap();
    assert_eq!(shape, vec![48, 96]);
    assert!(depth.iter().any(|d| *d > 0.0));
    let (w, h, _) = nexo::image::read_png_rgb(&f.join("CAM_BACK.png")).unwrap();
    assert_eq!((w, h), (96, 48));
    let (shape, _) = nexo::npy::load::<f32>(&f.join("anchors.npy")).unwrap();
    assert_eq!(shape, vec![6, 256, 3]);
    let (shape, _) = nexo::npy::load::<f32>(&f.join("erpe_angles.npy")).unwrap();
    assert_eq!(shape, vec![6, 18, 2]);
    nexo::calib::load_rig(&f.join("rig.toml")).unwrap();
}

#[test]
fn erpe_writes_theta_phi_table() {
    let out = tmp("erpe").join("t.npy");
    for rig in ["nuscenes", "ddad", "waymo5"] {
        let st = nexo()
            .args([
                "erpe",
                "--rig",
                rig,
                "--input-size",
                "288x160",
                "--patch",
                "16",
                "--out",
            ])
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        let (shape, t) = nexo::npy::load::<f32>(&out).unwrap();
        let v = nexo::calib::shipped_rig(rig).unwrap().len();
        assert_eq!(shape, vec![v, 180, 2]);
        assert_eq!(
            t,
            nexo::erpe::angles(
                &nexo::calib::shipped_rig(rig).unwrap(),
                &nexo::erpe::PatchGrid::new(288, 160, 16).unwrap()
            )
        );
    }
}

#[test]
fn bad_rigs_and_sizes_exit_nonzero_with_the_validation_message() {
    let dir = tmp("bad");
    let rig = dir.join("bad.toml");
    std::fs::write(
        &rig,
        "[[camera]]\nname = \"A\"\nwidth = 100\nheight = 50\nfx = -1.0\nfy = 1.0\ncx = 50.0\ncy = 25.0\nrotation = [1.0, 0.0, 0.0, 0.0]\ntranslation = [0.0, 0.0, 0.0]\n",
    )
    .unwrap();
    let out = dir.join("x.npy");
    let st = nexo()
        .args(["erpe", "--rig"])
        .arg(&rig)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(st.status.code(), Some(1));
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("camera A") && err.contains("fx"), "{err}");
    assert!(!err.contains("panicked"));
    for args in [
        vec!["erpe", "--rig", "nosuchrig", "--out", "/tmp/x.npy"],
        vec!["erpe", "--input-size", "290x160", "--out", "/tmp/x.npy"],
        vec!["erpe", "--input-size", "axb", "--out", "/tmp/x.npy"],
        vec!["synth", "--size", "0x10", "--out", "/tmp/nexo-never"],
    ] {
        let st = nexo().args(&args).output().unwrap();
        assert_eq!(st.status.code(), Some(1), "{args:?}");
        assert!(!String::from_utf8_lossy(&st.stderr).contains("panicked"));
    }
}
