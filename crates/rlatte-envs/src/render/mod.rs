//! Headless offscreen rendering of a MuJoCo model: RGB frames from a fixed camera, u8,
//! channels-first, rows top-to-bottom.
//!
//! Two OpenGL backends, both loaded at run time with dlopen so nothing links GL at build time:
//! EGL (Mesa's device or surfaceless platform; no display and no GPU needed) and OSMesa as the
//! fallback. [`GlBackend::Auto`] follows `MUJOCO_GL=egl|osmesa` as dm_control spells it, and
//! otherwise tries EGL first, then OSMesa.
//!
//! [`VisualMode::Faithful`] renders exactly as dm_control's `Physics.render(camera_id=0)` does:
//! default `mjvOption`, the default scene flags (shadows and reflections on) and the model's own
//! offscreen multisampling (`visual/quality/offsamples`). [`VisualMode::Fast`] turns off
//! shadows, reflections and multisampling: much cheaper on a CPU rasteriser, but the images
//! differ from dm_control's (no shadows, aliased edges, a matte floor).
//!
//! MuJoCo keeps one process-wide table of GL function pointers, so one process renders with one
//! backend: asking for the other after the first renderer was made is an error, not a crash.

mod egl;
mod gl_loader;
mod osmesa;

use std::mem::ManuallyDrop;
use std::sync::Mutex;

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use crate::env::PixelShape;
use crate::error::EnvError;

use egl::EglContextHandle;
use osmesa::OsMesaContextHandle;

/// Extra scene slots for decorative geoms (tendons, lights), above the model's own geoms.
const EXTRA_SCENE_GEOMS: usize = 1000;

/// Which OpenGL implementation renders the frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum GlBackend {
    /// `MUJOCO_GL=egl|osmesa` when set; otherwise EGL, then OSMesa when EGL cannot start.
    #[default]
    Auto,
    /// EGL with no surface (Mesa's llvmpipe on a machine without GPU).
    Egl,
    /// OSMesa, Mesa's off-screen software rasteriser.
    Osmesa,
}

impl GlBackend {
    /// The concrete backend `Auto` resolves to from the value of `MUJOCO_GL` (None: unset), or an
    /// error for a value this crate cannot render with. `Auto` with MUJOCO_GL unset stays `Auto`.
    pub fn from_mujoco_gl(value: Option<&str>) -> Result<GlBackend, EnvError> {
        match value.map(str::trim) {
            None | Some("") => Ok(GlBackend::Auto),
            Some(v) if v.eq_ignore_ascii_case("egl") => Ok(GlBackend::Egl),
            Some(v) if v.eq_ignore_ascii_case("osmesa") => Ok(GlBackend::Osmesa),
            Some(v) => Err(EnvError::Render(format!(
                "MUJOCO_GL={v} is not supported; use MUJOCO_GL=egl or MUJOCO_GL=osmesa, or unset it \
                 to try EGL, then OSMesa"
            ))),
        }
    }

    /// Lower-case name, as `MUJOCO_GL` spells it.
    pub fn name(self) -> &'static str {
        match self {
            GlBackend::Auto => "auto",
            GlBackend::Egl => "egl",
            GlBackend::Osmesa => "osmesa",
        }
    }
}

/// How faithfully frames follow the model's visual settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum VisualMode {
    /// The model's own settings, as dm_control renders them (shadows, reflections,
    /// multisampling as in the XML).
    #[default]
    Faithful,
    /// No shadows, no reflections, no multisampling: faster, and the images differ from
    /// dm_control's.
    Fast,
}

/// What to render and how.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderConfig {
    /// Frame width in pixels (at most the model's `visual/global/offwidth`, 640 by default).
    pub width: usize,
    /// Frame height in pixels (at most the model's `visual/global/offheight`, 480 by default).
    pub height: usize,
    /// Fixed camera id of the model (dm_control's pixel tasks use camera 0).
    pub camera: usize,
    /// OpenGL backend.
    pub backend: GlBackend,
    /// Faithful (dm_control's images) or fast.
    pub mode: VisualMode,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            width: 100,
            height: 100,
            camera: 0,
            backend: GlBackend::Auto,
            mode: VisualMode::Faithful,
        }
    }
}

/// An open OpenGL context of one of the backends.
enum GlContext {
    Egl(EglContextHandle),
    OsMesa(OsMesaContextHandle),
}

thread_local! {
    /// The GL context current on this thread (its address), to skip redundant make-current calls.
    static CURRENT: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

impl GlContext {
    /// The native context handle, which identifies the context while it lives.
    fn key(&self) -> usize {
        match self {
            GlContext::Egl(c) => c.handle(),
            GlContext::OsMesa(c) => c.handle(),
        }
    }

    fn make_current(&self) -> Result<(), String> {
        if CURRENT.with(|c| c.get()) == self.key() {
            return Ok(());
        }
        match self {
            GlContext::Egl(c) => c.make_current(),
            GlContext::OsMesa(c) => c.make_current(),
        }?;
        CURRENT.with(|c| c.set(self.key()));
        Ok(())
    }

    /// Forgets that this context is current (before it is destroyed).
    fn forget_current(&self) {
        CURRENT.with(|c| {
            if c.get() == self.key() {
                c.set(0)
            }
        });
    }

    fn gl_version(&self) -> Option<String> {
        match self {
            GlContext::Egl(c) => c.gl_version(),
            GlContext::OsMesa(c) => c.gl_version(),
        }
    }

    fn describe(&self, version: &str) -> String {
        match self {
            GlContext::Egl(c) => format!("EGL ({}), OpenGL {version}", c.vendor),
            GlContext::OsMesa(_) => format!("OSMesa, OpenGL {version}"),
        }
    }

    fn backend(&self) -> GlBackend {
        match self {
            GlContext::Egl(_) => GlBackend::Egl,
            GlContext::OsMesa(_) => GlBackend::Osmesa,
        }
    }
}

/// Serialises all GL work of the process: MuJoCo's GL function table and context set-up are
/// process-wide, and concurrent renderers on several threads crash Mesa's EGL stack. llvmpipe
/// spreads each frame over its own threads, so little is lost.
static GL_LOCK: Mutex<()> = Mutex::new(());

/// Takes [`GL_LOCK`], ignoring poisoning (a panic elsewhere leaves no GL state half-changed).
fn gl_lock() -> std::sync::MutexGuard<'static, ()> {
    GL_LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// The backend this process renders with, fixed by the first renderer (see the module docs).
static PROCESS_BACKEND: Mutex<Option<GlBackend>> = Mutex::new(None);

/// Opens a context of `wanted` (a concrete backend), refusing a second backend in one process.
fn open_backend(wanted: GlBackend, width: usize, height: usize) -> Result<GlContext, String> {
    let mut fixed = PROCESS_BACKEND.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(b) = fixed.filter(|&b| b != wanted) {
        return Err(format!(
            "this process already renders with {}; MuJoCo's GL function table is process-wide, so \
             {} cannot start in the same process",
            b.name(),
            wanted.name()
        ));
    }
    let context = match wanted {
        GlBackend::Egl => GlContext::Egl(EglContextHandle::new()?),
        GlBackend::Osmesa => GlContext::OsMesa(OsMesaContextHandle::new(width, height)?),
        GlBackend::Auto => unreachable!("open_backend takes a concrete backend"),
    };
    *fixed = Some(wanted);
    Ok(context)
}

/// Resolves the configured backend (and MUJOCO_GL) and opens a context, with an error that names
/// the missing libraries and the other backend when none starts.
fn open_context(cfg: &RenderConfig) -> Result<GlContext, EnvError> {
    let wanted = match cfg.backend {
        GlBackend::Auto => GlBackend::from_mujoco_gl(std::env::var("MUJOCO_GL").ok().as_deref())?,
        b => b,
    };
    let (w, h) = (cfg.width, cfg.height);
    match wanted {
        GlBackend::Egl => open_backend(GlBackend::Egl, w, h).map_err(|e| {
            EnvError::Render(format!(
                "the EGL backend cannot start: {e}. The other backend is OSMesa \
                 (backend: Osmesa or MUJOCO_GL=osmesa; needs {})",
                osmesa::missing_library_hint()
            ))
        }),
        GlBackend::Osmesa => open_backend(GlBackend::Osmesa, w, h).map_err(|e| {
            EnvError::Render(format!(
                "the OSMesa backend cannot start: {e}. The other backend is EGL \
                 (backend: Egl or MUJOCO_GL=egl; needs {})",
                egl::missing_library_hint()
            ))
        }),
        GlBackend::Auto => match open_backend(GlBackend::Egl, w, h) {
            Ok(c) => Ok(c),
            Err(egl_err) => open_backend(GlBackend::Osmesa, w, h).map_err(|os_err| {
                EnvError::Render(format!(
                    "no OpenGL backend can start. EGL: {egl_err}. OSMesa: {os_err}. Install {} or {}",
                    egl::missing_library_hint(),
                    osmesa::missing_library_hint()
                ))
            }),
        },
    }
}

/// The parts of a renderer that live in a GL context. Field order is drop order: the scene and
/// MuJoCo's context go before the GL context itself.
struct GlParts {
    scene: MjvScene,
    context: MjrContext,
    gl: GlContext,
}

/// Renders RGB frames of one model from one fixed camera.
///
/// Made once per environment; [`Renderer::render`] makes its context current, so several
/// renderers (one per environment) can live in one thread, and renderers on several threads
/// take turns (all GL work of the process is serialised by one lock). A renderer is not `Send`:
/// make it (and the environment holding it) on the thread that renders with it.
pub struct Renderer {
    /// Everything bound to the GL context, dropped under [`GL_LOCK`] with the context current.
    gl_parts: ManuallyDrop<GlParts>,
    option: MjvOption,
    perturb: MjvPerturb,
    camera: MjvCamera,
    config: RenderConfig,
    backend: GlBackend,
    gl_info: String,
    /// Bottom-up interleaved RGB as OpenGL reads it, `[h, w, 3]`.
    hwc: Vec<u8>,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("config", &self.config)
            .field("backend", &self.backend)
            .finish()
    }
}

impl Renderer {
    /// Opens a headless GL context and MuJoCo's rendering context for `model`.
    ///
    /// Errors (never panics) when the size is zero or larger than the model's offscreen buffer,
    /// when the camera does not exist, or when no backend can start (the message names the
    /// missing libraries and the other backend).
    pub fn new(model: &MjModel, cfg: &RenderConfig) -> Result<Renderer, EnvError> {
        let global = &model.vis().global;
        let (offw, offh) = (
            global.offwidth.max(0) as usize,
            global.offheight.max(0) as usize,
        );
        if cfg.width == 0 || cfg.height == 0 {
            return Err(EnvError::Render(format!(
                "render size {}x{} is empty; width and height must be at least 1",
                cfg.width, cfg.height
            )));
        }
        if cfg.width > offw || cfg.height > offh {
            return Err(EnvError::Render(format!(
                "render size {}x{} exceeds the model's offscreen buffer {offw}x{offh} \
                 (<visual><global offwidth=.. offheight=../></visual>)",
                cfg.width, cfg.height
            )));
        }
        let ncam = model.ncam().max(0) as usize;
        if cfg.camera >= ncam {
            return Err(EnvError::Render(format!(
                "camera {} does not exist: the model has {ncam} fixed cameras",
                cfg.camera
            )));
        }

        let _guard = gl_lock();
        let gl = open_context(cfg)?;
        let backend = gl.backend();
        gl.make_current().map_err(EnvError::Render)?;
        // MuJoCo aborts the process when the current context lacks OpenGL 1.5: check first.
        let version = gl.gl_version().ok_or_else(|| {
            EnvError::Render(format!(
                "the {} context answers no GL_VERSION",
                backend.name()
            ))
        })?;
        if !gl_version_at_least(&version, 1, 5) {
            return Err(EnvError::Render(format!(
                "the {} context offers OpenGL {version}; MuJoCo needs 1.5 or later",
                backend.name()
            )));
        }

        let mut scene = MjvScene::new(model, model.ngeom().max(0) as usize + EXTRA_SCENE_GEOMS);
        // MuJoCo's context is made from a copy of the model whose offscreen buffer is exactly
        // the frame size (the model's own 640x480 costs clears and resolves of pixels never
        // read; the frame is byte-identical, see tests/render_egl.rs), and, in fast mode, has
        // no multisampling.
        let mut context_model = model.clone();
        // SAFETY: only visual settings of the copy change; counts and layout stay the same.
        unsafe {
            let vis = &mut context_model.ffi_mut().vis;
            vis.global.offwidth = cfg.width as i32;
            vis.global.offheight = cfg.height as i32;
            if cfg.mode == VisualMode::Fast {
                vis.quality.offsamples = 0;
            }
        }
        // SAFETY: the GL context was made current just above, on this thread, and stays alive
        // (and is made current again) until the MjrContext is dropped.
        let mut context = unsafe { MjrContext::new(&context_model) };
        drop(context_model);
        context.offscreen();
        if cfg.mode == VisualMode::Fast {
            // SAFETY: writes two entries of the scene's render-flag array.
            let flags = unsafe { &mut scene.ffi_mut().flags };
            flags[MjtRndFlag::mjRND_SHADOW as usize] = 0;
            flags[MjtRndFlag::mjRND_REFLECTION as usize] = 0;
        }
        let gl_info = gl.describe(&version);
        Ok(Renderer {
            gl_info,
            gl_parts: ManuallyDrop::new(GlParts { scene, context, gl }),
            option: MjvOption::default(),
            perturb: MjvPerturb::default(),
            camera: MjvCamera::new_fixed(cfg.camera),
            config: cfg.clone(),
            backend,
            hwc: vec![0; 3 * cfg.width * cfg.height],
        })
    }

    /// The configuration this renderer was made with.
    pub fn config(&self) -> &RenderConfig {
        &self.config
    }

    /// The backend that actually renders (`Egl` or `Osmesa`, never `Auto`).
    pub fn backend(&self) -> GlBackend {
        self.backend
    }

    /// The GL implementation in words, e.g. `EGL (Mesa Project), OpenGL 4.5 (Compatibility
    /// Profile) Mesa 22.3.6`.
    pub fn gl_info(&self) -> &str {
        &self.gl_info
    }

    /// Shape of one frame: `[3, height, width]`.
    pub fn shape(&self) -> PixelShape {
        PixelShape {
            channels: 3,
            height: self.config.height,
            width: self.config.width,
        }
    }

    /// Renders the current state of `data` (its kinematics must be up to date, e.g. after
    /// `mj_forward` or a step) into `out`, resized to `3 * height * width`: channels-first u8,
    /// rows top-to-bottom.
    pub fn render<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        out: &mut Vec<u8>,
    ) -> Result<(), EnvError> {
        let parts = &mut *self.gl_parts;
        if !parts.scene.is_compatible_with_model(data.model()) {
            return Err(EnvError::Render(
                "the data belongs to another model than the one this renderer was made for".into(),
            ));
        }
        let _guard = gl_lock();
        parts.gl.make_current().map_err(EnvError::Render)?;
        parts
            .scene
            .update(data, &self.option, &self.perturb, &mut self.camera);
        let (w, h) = (self.config.width, self.config.height);
        let viewport = MjrRectangle::new(0, 0, w as i32, h as i32);
        parts.scene.render(&viewport, &parts.context);
        parts
            .context
            .read_pixels(Some(&mut self.hwc), None, &viewport)
            .map_err(|e| EnvError::Render(format!("reading the rendered pixels failed: {e}")))?;
        out.resize(3 * w * h, 0);
        bottom_up_hwc_to_chw(&self.hwc, w, h, out);
        Ok(())
    }
}

impl Drop for Renderer {
    fn drop(&mut self) {
        // MuJoCo frees its GL objects in MjrContext's drop: the context must be current, and
        // the lock held until the fields (dropped after this body) are gone.
        let guard = gl_lock();
        let _ = self.gl_parts.gl.make_current();
        self.gl_parts.gl.forget_current();
        // SAFETY: dropped exactly once, here, and never touched again.
        unsafe { ManuallyDrop::drop(&mut self.gl_parts) };
        drop(guard);
    }
}

/// Converts an interleaved RGB image whose first row is the bottom one (OpenGL's order) into
/// channels-first planes whose first row is the top one. `out` holds `3 * w * h` bytes.
pub fn bottom_up_hwc_to_chw(hwc: &[u8], w: usize, h: usize, out: &mut [u8]) {
    let plane = w * h;
    for y in 0..h {
        let src = &hwc[(h - 1 - y) * w * 3..(h - y) * w * 3];
        let row = y * w;
        for (x, px) in src.chunks_exact(3).enumerate() {
            out[row + x] = px[0];
            out[plane + row + x] = px[1];
            out[2 * plane + row + x] = px[2];
        }
    }
}

/// True when a GL_VERSION string such as `4.5 (Compatibility Profile) Mesa 22.3.6` is at least
/// `major.minor`.
fn gl_version_at_least(version: &str, major: u32, minor: u32) -> bool {
    let mut parts = version
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty());
    let maj = parts
        .next()
        .and_then(|s| s.parse::<u32>().ok())
        .unwrap_or(0);
    let min = parts
        .next()
        .and_then(|s| s.parse::<u32>().ok())
        .unwrap_or(0);
    (maj, min) >= (major, minor)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flip_and_transpose() {
        // 2x2 image, bottom row first: bottom-left red, bottom-right green, top-left blue,
        // top-right white.
        let hwc = [255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255];
        let mut out = vec![0; 12];
        bottom_up_hwc_to_chw(&hwc, 2, 2, &mut out);
        // R plane (top row first): blue(0) white(255) / red(255) green(0)
        assert_eq!(&out[0..4], &[0, 255, 255, 0]);
        assert_eq!(&out[4..8], &[0, 255, 0, 255]);
        assert_eq!(&out[8..12], &[255, 255, 0, 0]);
    }

    #[test]
    fn gl_versions() {
        assert!(gl_version_at_least(
            "4.5 (Compatibility Profile) Mesa 22.3.6",
            1,
            5
        ));
        assert!(gl_version_at_least("1.5", 1, 5));
        assert!(!gl_version_at_least("1.4 Mesa", 1, 5));
        assert!(!gl_version_at_least("garbage", 1, 5));
    }

    #[test]
    fn mujoco_gl_values() {
        assert_eq!(GlBackend::from_mujoco_gl(None).unwrap(), GlBackend::Auto);
        assert_eq!(
            GlBackend::from_mujoco_gl(Some("EGL")).unwrap(),
            GlBackend::Egl
        );
        assert_eq!(
            GlBackend::from_mujoco_gl(Some("osmesa")).unwrap(),
            GlBackend::Osmesa
        );
        let err = GlBackend::from_mujoco_gl(Some("glfw"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("egl") && err.contains("osmesa"), "{err}");
    }

    #[test]
    fn config_serde_defaults_and_unknown_fields() {
        let cfg: RenderConfig = serde_json::from_str(r#"{"width": 84, "mode": "Fast"}"#).unwrap();
        assert_eq!(
            (cfg.width, cfg.height, cfg.mode),
            (84, 100, VisualMode::Fast)
        );
        assert!(serde_json::from_str::<RenderConfig>(r#"{"widht": 84}"#).is_err());
    }
}
