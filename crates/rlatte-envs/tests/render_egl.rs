//! Rendering with the EGL backend: frames of every DMC task against dm_control's own renders
//! (tests/fixtures/render/, made by scripts/dmc_render_reference.py), fast mode, bad input.
//!
//! One test binary is one process, and one process renders with one backend, so the OSMesa
//! checks live in tests/render_osmesa.rs.
#![cfg(feature = "mujoco")]

mod common;
mod render_common;

use render_common::*;
use rlatte_envs::render::{GlBackend, RenderConfig, Renderer, VisualMode};

fn faithful(r: &Reference) -> RenderConfig {
    RenderConfig {
        width: r.width,
        height: r.height,
        backend: GlBackend::Egl,
        ..Default::default()
    }
}

#[test]
fn egl_frames_match_dm_control() {
    let mut report = Vec::new();
    for (task, domain) in TASKS {
        let r = load_reference(task);
        let (model, mut data) = reference_physics(domain, &r);
        let mut renderer = Renderer::new(&model, &faithful(&r)).expect("EGL renderer");
        assert_eq!(renderer.backend(), GlBackend::Egl);
        let mut out = Vec::new();
        renderer.render(&mut data, &mut out).unwrap();
        assert_eq!(out.len(), 3 * r.width * r.height);
        let mad = mean_abs_diff(&out, &r.chw);
        report.push(format!("{task}: {mad:.4}/255"));
        if std::env::var_os("RLATTE_SAVE_FRAMES").is_some() {
            save_png_chw(
                &format!("/tmp/rlatte_{task}_egl.png"),
                &out,
                r.height,
                r.width,
            );
        }
    }
    eprintln!("mean |ours - dm_control|: {}", report.join(", "));
    for line in &report {
        let mad: f64 = line
            .split(": ")
            .nth(1)
            .unwrap()
            .trim_end_matches("/255")
            .parse()
            .unwrap();
        assert!(mad < 2.0, "frame differs from dm_control's: {line}");
    }
}

#[test]
fn fast_mode_changes_the_image_but_not_the_scene() {
    // Finger casts clear shadows on the floor: fast mode must differ from faithful, but stay a
    // picture of the same scene.
    let r = load_reference("walker_walk");
    let (model, mut data) = reference_physics("walker", &r);
    let mut fast = Renderer::new(
        &model,
        &RenderConfig {
            mode: VisualMode::Fast,
            ..faithful(&r)
        },
    )
    .unwrap();
    let mut out = Vec::new();
    fast.render(&mut data, &mut out).unwrap();
    let mad = mean_abs_diff(&out, &r.chw);
    assert!(mad > 0.5, "fast mode looks exactly like faithful ({mad})");
    assert!(mad < 40.0, "fast mode is not the same scene ({mad})");
}

#[test]
fn renders_any_size_and_repeatably() {
    let (model, mut data) = load_model("cheetah");
    data.forward();
    for (w, h) in [(100, 100), (84, 84), (64, 48)] {
        let cfg = RenderConfig {
            width: w,
            height: h,
            backend: GlBackend::Egl,
            ..Default::default()
        };
        let mut r = Renderer::new(&model, &cfg).unwrap();
        assert_eq!(r.shape().len(), 3 * w * h);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        r.render(&mut data, &mut a).unwrap();
        r.render(&mut data, &mut b).unwrap();
        assert_eq!(a.len(), 3 * w * h);
        assert_eq!(a, b, "two renders of one state differ at {w}x{h}");
    }
}

#[test]
fn image_is_top_to_bottom() {
    // Cartpole's camera looks at the rail with the floor below: the bottom rows show the floor
    // (grid texture, darker blue) and the top rows the skybox; compare to dm_control's frame
    // flipped, which must be far off while the frame itself matches.
    let r = load_reference("cartpole_swingup");
    let (model, mut data) = reference_physics("cartpole", &r);
    let mut renderer = Renderer::new(&model, &faithful(&r)).unwrap();
    let mut out = Vec::new();
    renderer.render(&mut data, &mut out).unwrap();
    let (w, h) = (r.width, r.height);
    let mut flipped = r.chw.clone();
    for c in 0..3 {
        for y in 0..h {
            let src = c * w * h + (h - 1 - y) * w;
            flipped[c * w * h + y * w..c * w * h + (y + 1) * w]
                .copy_from_slice(&r.chw[src..src + w]);
        }
    }
    assert!(mean_abs_diff(&out, &r.chw) < mean_abs_diff(&out, &flipped) / 4.0);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let (model, _) = load_model("reacher");
    let too_big = RenderConfig {
        width: 4000,
        height: 10,
        backend: GlBackend::Egl,
        ..Default::default()
    };
    let e = Renderer::new(&model, &too_big).unwrap_err().to_string();
    assert!(e.contains("offscreen buffer"), "{e}");
    let empty = RenderConfig {
        width: 0,
        ..Default::default()
    };
    assert!(Renderer::new(&model, &empty).is_err());
    let no_cam = RenderConfig {
        camera: 99,
        ..Default::default()
    };
    let e = Renderer::new(&model, &no_cam).unwrap_err().to_string();
    assert!(e.contains("camera 99"), "{e}");
    // This process renders with EGL; OSMesa is refused with a reason rather than crashing.
    let mut ok = Renderer::new(
        &model,
        &RenderConfig {
            backend: GlBackend::Egl,
            ..Default::default()
        },
    );
    assert!(ok.is_ok());
    ok = Renderer::new(
        &model,
        &RenderConfig {
            backend: GlBackend::Osmesa,
            ..Default::default()
        },
    );
    let e = ok.unwrap_err().to_string();
    assert!(
        e.contains("already renders with egl") && e.contains("EGL"),
        "{e}"
    );
    // Data of another model.
    let (_, mut other) = load_model("cartpole");
    other.forward();
    let mut r = Renderer::new(
        &model,
        &RenderConfig {
            backend: GlBackend::Egl,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(r.render(&mut other, &mut Vec::new()).is_err());
}
