//! Helpers shared by the render test binaries: loading a DMC model, reading the dm_control
//! reference fixtures, comparing frames. Every helper that touches MuJoCo first runs
//! `common::init()` (tests/common/mod.rs: MuJoCo logs to the console, not to a file); each test
//! binary that uses this module declares `mod common;` too.
#![allow(dead_code)]

use std::path::PathBuf;

use mujoco_rs::prelude::*;

/// Folder of the DMC model files (RLATTE_DMC_MODELS, set by .cargo/config.toml).
pub fn models_dir() -> PathBuf {
    PathBuf::from(
        std::env::var("RLATTE_DMC_MODELS").expect("RLATTE_DMC_MODELS is set by .cargo/config.toml"),
    )
}

/// Loads `<domain>.xml` and makes its data.
pub fn load_model(domain: &str) -> (Box<MjModel>, MjData<Box<MjModel>>) {
    crate::common::init();
    let path = models_dir().join(format!("{domain}.xml"));
    let model = MjModel::from_xml(&path).unwrap_or_else(|e| panic!("load {}: {e}", path.display()));
    let data = MjData::new(Box::new(model.clone()));
    (Box::new(model), data)
}

/// Writes a CHW u8 frame as an RGB PNG (for looking at a frame by hand).
pub fn save_png_chw(path: &str, chw: &[u8], h: usize, w: usize) {
    let hwc = chw_to_hwc(chw, h, w);
    image::RgbImage::from_raw(w as u32, h as u32, hwc)
        .unwrap()
        .save(path)
        .unwrap();
}

/// Channels-first to interleaved.
pub fn chw_to_hwc(chw: &[u8], h: usize, w: usize) -> Vec<u8> {
    let plane = h * w;
    let mut out = vec![0; 3 * plane];
    for i in 0..plane {
        for c in 0..3 {
            out[3 * i + c] = chw[c * plane + i];
        }
    }
    out
}

/// The seven tasks and their model files.
pub const TASKS: [(&str, &str); 7] = [
    ("cartpole_swingup", "cartpole"),
    ("walker_walk", "walker"),
    ("cheetah_run", "cheetah"),
    ("finger_spin", "finger"),
    ("reacher_easy", "reacher"),
    ("ball_in_cup_catch", "ball_in_cup"),
    ("hopper_stand", "hopper"),
];

/// One dm_control reference: the frame and the state it shows.
pub struct Reference {
    /// Task name.
    pub task: String,
    /// Frame size.
    pub width: usize,
    /// Frame size.
    pub height: usize,
    /// dm_control's frame, channels-first.
    pub chw: Vec<u8>,
    /// Joint positions.
    pub qpos: Vec<f64>,
    /// Joint velocities.
    pub qvel: Vec<f64>,
    /// Model values the task changed: (field, row, values).
    pub model: Vec<(String, usize, Vec<f64>)>,
}

fn fixtures_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/render")
}

/// Reads tests/fixtures/render/<task>.{png,json}.
pub fn load_reference(task: &str) -> Reference {
    let dir = fixtures_dir();
    let text = std::fs::read_to_string(dir.join(format!("{task}.json"))).expect("fixture json");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let nums = |key: &str| -> Vec<f64> {
        v[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let model = v["model"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| {
            let vals = o["value"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            (
                o["field"].as_str().unwrap().to_owned(),
                o["index"].as_u64().unwrap() as usize,
                vals,
            )
        })
        .collect();
    let img = image::open(dir.join(format!("{task}.png")))
        .expect("fixture png")
        .to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let hwc = img.into_raw();
    let plane = w * h;
    let mut chw = vec![0; 3 * plane];
    for i in 0..plane {
        for c in 0..3 {
            chw[c * plane + i] = hwc[3 * i + c];
        }
    }
    assert_eq!(
        (w, h),
        (
            v["width"].as_u64().unwrap() as usize,
            v["height"].as_u64().unwrap() as usize
        )
    );
    Reference {
        task: task.to_owned(),
        width: w,
        height: h,
        chw,
        qpos: nums("qpos"),
        qvel: nums("qvel"),
        model,
    }
}

/// Writes the recorded model values into `model` (the fields the seven tasks change).
pub fn apply_model_values(model: &mut MjModel, values: &[(String, usize, Vec<f64>)]) {
    for (field, row, vals) in values {
        // SAFETY: pointers into the model's own arrays, rows checked against the counts below.
        unsafe {
            let m = model.ffi_mut();
            match field.as_str() {
                "geom_pos" | "geom_size" | "site_pos" | "site_size" | "body_pos" => {
                    let (ptr, n) = match field.as_str() {
                        "geom_pos" => (m.geom_pos, m.ngeom),
                        "geom_size" => (m.geom_size, m.ngeom),
                        "site_pos" => (m.site_pos, m.nsite),
                        "site_size" => (m.site_size, m.nsite),
                        _ => (m.body_pos, m.nbody),
                    };
                    assert!((*row as i64) < n && vals.len() == 3, "{field}[{row}]");
                    for (k, &x) in vals.iter().enumerate() {
                        *ptr.add(3 * row + k) = x;
                    }
                }
                "geom_rgba" | "site_rgba" | "mat_rgba" => {
                    let (ptr, n) = match field.as_str() {
                        "geom_rgba" => (m.geom_rgba, m.ngeom),
                        "site_rgba" => (m.site_rgba, m.nsite),
                        _ => (m.mat_rgba, m.nmat),
                    };
                    assert!((*row as i64) < n && vals.len() == 4, "{field}[{row}]");
                    for (k, &x) in vals.iter().enumerate() {
                        *ptr.add(4 * row + k) = x as f32;
                    }
                }
                other => {
                    panic!("fixture changes model field {other}, which this test cannot apply")
                }
            }
        }
    }
}

/// Builds model and data in the reference state (model values, qpos, qvel, mj_forward).
pub fn reference_physics(domain: &str, r: &Reference) -> (Box<MjModel>, MjData<Box<MjModel>>) {
    crate::common::init();
    let path = models_dir().join(format!("{domain}.xml"));
    let mut model = MjModel::from_xml(&path).unwrap();
    apply_model_values(&mut model, &r.model);
    let mut data = MjData::new(Box::new(model.clone()));
    data.qpos_mut().copy_from_slice(&r.qpos);
    data.qvel_mut().copy_from_slice(&r.qvel);
    data.forward();
    (Box::new(model), data)
}

/// Mean absolute difference of two equally long u8 images, in units of 1/255.
pub fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}
