//! Synthetic surround world: a seeded procedural street, a ray-cast camera renderer with
//! ground-truth depth, a spinning-LiDAR simulator, rig jitter, and the dataset writer
//! behind `nexo synth`.

pub mod bvh;
pub mod dataset;
pub mod jitter;
pub mod lidar;
pub mod native;
pub mod noise;
pub mod recording;
pub mod render;
pub mod world;

use crate::calib::Rig;
use crate::rng::Rng;
use lidar::LidarConfig;
use world::{Pose, World};

/// How frames are drawn.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    /// Render size for every camera; `None` = each camera's native size.
    pub size: Option<(u32, u32)>,
    pub lidar: LidarConfig,
    /// Cast shadow rays (sun occlusion).
    pub shadows: bool,
    /// Consecutive frames that share one world (a "scene"); the next scene is a new world.
    pub scene_length: u32,
    /// Time between frames, seconds (0.1: a 10 Hz camera rig).
    pub frame_dt: f64,
    /// Perturb or redraw the rig once per scene (see [`jitter`]): the frames of one drive
    /// share their rig, as a vehicle's do.
    pub jitter: bool,
    /// With `jitter`, also give cameras lens models: radial–tangential distortion on
    /// perspective cameras, and whole fisheye rigs (see [`jitter`]).
    pub lenses: bool,
    /// With `lenses`, the share of scenes drawn as fisheye rigs (the rest get plumb_bob
    /// perspective cameras).
    pub fisheye_share: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            size: None,
            lidar: LidarConfig::default(),
            shadows: true,
            scene_length: 8,
            frame_dt: 0.1,
            jitter: false,
            lenses: false,
            fisheye_share: 0.25,
        }
    }
}

/// One rendered frame.
pub struct SynthFrame {
    /// The rig these images were rendered with (at the render size).
    pub rig: Rig,
    /// RGB u8, row-major, one per camera.
    pub images: Vec<Vec<u8>>,
    /// Ground-truth z-depth in metres (0 = sky), one per camera.
    pub depths: Vec<Vec<f32>>,
    /// LiDAR points in the ego frame, stride 5: x, y, z, intensity, ring.
    pub lidar: Vec<f32>,
    pub pose: Pose,
    pub scene: u64,
    pub timestamp_us: u64,
}

/// Frame generator for one base rig and seed; caches the current world.
pub struct Synth {
    base: Rig,
    seed: u64,
    cfg: SynthConfig,
    world: Option<(u64, World)>,
}

impl Synth {
    pub fn new(base: Rig, seed: u64, cfg: SynthConfig) -> Synth {
        Synth {
            base,
            seed,
            cfg,
            world: None,
        }
    }

    pub fn config(&self) -> &SynthConfig {
        &self.cfg
    }

    /// The rig frames are rendered with when not jittered.
    pub fn render_rig(&self) -> Rig {
        match self.cfg.size {
            Some((w, h)) => self.base.resized(w, h),
            None => self.base.clone(),
        }
    }

    /// Renders frame `index` (deterministic in seed and index).
    pub fn frame(&mut self, index: u64) -> SynthFrame {
        let len = self.cfg.scene_length.max(1) as u64;
        let scene = index / len;
        let t = (index % len) as f64 * self.cfg.frame_dt;
        let world_seed = Rng::fork(self.seed, 0x5CE7E ^ scene).next_u64();
        if self.world.as_ref().map(|(s, _)| *s) != Some(world_seed) {
            self.world = Some((world_seed, World::generate(world_seed)));
        }
        let world = &self.world.as_ref().expect("world was just generated").1;
        let mut rng = Rng::fork(self.seed, 0xF4A3E ^ index);
        let rig = if self.cfg.jitter {
            // One rig per scene: drawn from the scene's own stream, whatever the frame.
            let mut rig_rng = Rng::fork(self.seed, 0x816 ^ scene);
            let (w, h) = self
                .cfg
                .size
                .unwrap_or((self.base.cameras[0].width, self.base.cameras[0].height));
            let rig = jitter::jitter_rig(&self.base, &mut rig_rng, w, h);
            if self.cfg.lenses {
                jitter::with_lenses(&rig, &mut rig_rng, self.cfg.fisheye_share)
            } else {
                rig
            }
        } else {
            self.render_rig()
        };
        let scene_geo = world.scene(t);
        let pose = world.ego_pose(t);
        let mut images = Vec::with_capacity(rig.len());
        let mut depths = Vec::with_capacity(rig.len());
        for cam in &rig.cameras {
            let n = (cam.width * cam.height) as usize;
            let mut rgb = vec![0u8; n * 3];
            let mut depth = vec![0f32; n];
            render::render_camera(
                &scene_geo,
                &pose,
                cam,
                &mut rgb,
                &mut depth,
                self.cfg.shadows,
            );
            images.push(rgb);
            depths.push(depth);
        }
        let lidar = lidar::scan(&scene_geo, &pose, &self.cfg.lidar, &mut rng);
        SynthFrame {
            rig,
            images,
            depths,
            lidar,
            pose,
            scene,
            timestamp_us: (index as f64 * self.cfg.frame_dt * 1e6) as u64,
        }
    }
}
