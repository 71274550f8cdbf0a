//! TEMPORARY A/B experiment (to be deleted).
#![cfg(feature = "mujoco")]
mod render_common;
use render_common::*;
use rlatte_envs::render::{GlBackend, RenderConfig, Renderer};
#[test]
fn ab() {
    for (task, domain) in [("cartpole_swingup", "cartpole"), ("walker_walk", "walker")] {
        let r = load_reference(task);
        let (model, mut data) = reference_physics(domain, &r);
        let cfg = RenderConfig { width: 84, height: 84, backend: GlBackend::Egl, ..Default::default() };
        std::env::remove_var("RLATTE_TMP_SMALLBUF");
        let mut a = Renderer::new(&model, &cfg).unwrap();
        std::env::set_var("RLATTE_TMP_SMALLBUF", "1");
        let mut b = Renderer::new(&model, &cfg).unwrap();
        let (mut oa, mut ob) = (Vec::new(), Vec::new());
        a.render(&mut data, &mut oa).unwrap();
        b.render(&mut data, &mut ob).unwrap();
        eprintln!("{task}: mad a {:.4} b {:.4}", mean_abs_diff(&oa, &r.chw), mean_abs_diff(&ob, &r.chw));
        let (mut ta, mut tb) = (0.0, 0.0);
        for _ in 0..5 {
            let t = std::time::Instant::now();
            for _ in 0..10 { a.render(&mut data, &mut oa).unwrap(); }
            ta += t.elapsed().as_secs_f64();
            let t = std::time::Instant::now();
            for _ in 0..10 { b.render(&mut data, &mut ob).unwrap(); }
            tb += t.elapsed().as_secs_f64();
        }
        eprintln!("{task}: default buffer {:.1} fps, small buffer {:.1} fps", 50.0 / ta, 50.0 / tb);
    }
}
