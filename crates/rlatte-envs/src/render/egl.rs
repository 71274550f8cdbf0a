//! Headless OpenGL context over EGL (Mesa's device or surfaceless platform), loaded with dlopen.
//!
//! The context is made current with no surface, as dm_control does: MuJoCo renders into its own
//! offscreen framebuffer object, so no window or pbuffer is needed. Nothing links libEGL at build
//! time; a machine without it gets an error naming the library and the OSMesa fallback.

use std::ffi::{c_char, c_void, CStr};
use std::ptr;
use std::sync::OnceLock;

use libloading::Library;

use super::gl_loader::{open_global, GlString, GL_VERSION};

type EglDisplay = *mut c_void;
type EglConfig = *mut c_void;
type EglContext = *mut c_void;
type EglDevice = *mut c_void;
type EglBoolean = u32;
type EglInt = i32;

const EGL_SUCCESS: EglInt = 0x3000;
const EGL_NONE: EglInt = 0x3038;
const EGL_RED_SIZE: EglInt = 0x3024;
const EGL_GREEN_SIZE: EglInt = 0x3023;
const EGL_BLUE_SIZE: EglInt = 0x3022;
const EGL_ALPHA_SIZE: EglInt = 0x3021;
const EGL_DEPTH_SIZE: EglInt = 0x3025;
const EGL_STENCIL_SIZE: EglInt = 0x3026;
const EGL_COLOR_BUFFER_TYPE: EglInt = 0x303F;
const EGL_RGB_BUFFER: EglInt = 0x308E;
const EGL_SURFACE_TYPE: EglInt = 0x3033;
const EGL_PBUFFER_BIT: EglInt = 0x0001;
const EGL_RENDERABLE_TYPE: EglInt = 0x3040;
const EGL_OPENGL_BIT: EglInt = 0x0008;
const EGL_OPENGL_API: u32 = 0x30A2;
const EGL_PLATFORM_DEVICE_EXT: u32 = 0x313F;
const EGL_PLATFORM_SURFACELESS_MESA: u32 = 0x31DD;
const EGL_VENDOR: EglInt = 0x3053;

type GetProcAddress = unsafe extern "C" fn(*const c_char) -> *mut c_void;
type GetError = unsafe extern "C" fn() -> EglInt;
type Initialize = unsafe extern "C" fn(EglDisplay, *mut EglInt, *mut EglInt) -> EglBoolean;
type ChooseConfig = unsafe extern "C" fn(
    EglDisplay,
    *const EglInt,
    *mut EglConfig,
    EglInt,
    *mut EglInt,
) -> EglBoolean;
type BindApi = unsafe extern "C" fn(u32) -> EglBoolean;
type CreateContext =
    unsafe extern "C" fn(EglDisplay, EglConfig, EglContext, *const EglInt) -> EglContext;
type DestroyContext = unsafe extern "C" fn(EglDisplay, EglContext) -> EglBoolean;
type MakeCurrent =
    unsafe extern "C" fn(EglDisplay, *mut c_void, *mut c_void, EglContext) -> EglBoolean;
type QueryString = unsafe extern "C" fn(EglDisplay, EglInt) -> *const c_char;
type QueryDevices = unsafe extern "C" fn(EglInt, *mut EglDevice, *mut EglInt) -> EglBoolean;
type GetPlatformDisplay = unsafe extern "C" fn(u32, *mut c_void, *const EglInt) -> EglDisplay;

/// The EGL entry points this module calls, resolved once from libEGL.
struct Api {
    get_proc_address: GetProcAddress,
    get_error: GetError,
    initialize: Initialize,
    choose_config: ChooseConfig,
    bind_api: BindApi,
    create_context: CreateContext,
    destroy_context: DestroyContext,
    make_current: MakeCurrent,
    query_string: QueryString,
}

/// The process's EGL library, API table and initialised display, opened once and never closed
/// (closing libEGL under Mesa's worker threads corrupts the heap).
struct Egl {
    api: Api,
    display: EglDisplay,
    vendor: String,
    _lib: Library,
}

// SAFETY: EGL entry points and EGLDisplay handles may be used from any thread.
unsafe impl Send for Egl {}
// SAFETY: as above; the struct is never mutated after initialisation.
unsafe impl Sync for Egl {}

static EGL: OnceLock<Result<Egl, String>> = OnceLock::new();

/// The process-wide EGL state, opened on first use.
fn egl() -> Result<&'static Egl, String> {
    EGL.get_or_init(open_egl).as_ref().map_err(Clone::clone)
}

/// Loads libEGL and opens a headless display.
fn open_egl() -> Result<Egl, String> {
    let lib = open_global(&["libEGL.so.1", "libEGL.so"]).map_err(|e| {
        format!(
            "cannot load libEGL ({e}); install {}",
            missing_library_hint()
        )
    })?;
    // SAFETY: the symbol types match the EGL 1.5 C prototypes.
    let api = unsafe {
        macro_rules! sym {
            ($name:literal) => {
                *lib.get(concat!($name, "\0").as_bytes())
                    .map_err(|e| format!("libEGL lacks {}: {e}", $name))?
            };
        }
        Api {
            get_proc_address: sym!("eglGetProcAddress"),
            get_error: sym!("eglGetError"),
            initialize: sym!("eglInitialize"),
            choose_config: sym!("eglChooseConfig"),
            bind_api: sym!("eglBindAPI"),
            create_context: sym!("eglCreateContext"),
            destroy_context: sym!("eglDestroyContext"),
            make_current: sym!("eglMakeCurrent"),
            query_string: sym!("eglQueryString"),
        }
    };
    let display = open_display(&api)?;
    // SAFETY: display is initialised; EGL_VENDOR is a valid name.
    let vendor = unsafe { c_str_or((api.query_string)(display, EGL_VENDOR), "unknown") };
    Ok(Egl {
        api,
        display,
        vendor,
        _lib: lib,
    })
}

/// One EGL context on the process's display.
pub(crate) struct EglContextHandle {
    egl: &'static Egl,
    context: EglContext,
    /// Who answered, e.g. `Mesa Project` (for error messages and the bench report).
    pub(crate) vendor: String,
}

/// Where and why opening EGL failed.
pub(crate) fn missing_library_hint() -> &'static str {
    "libEGL.so.1 with Mesa's EGL driver (Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)"
}

impl EglContextHandle {
    /// Opens the process's headless display on first use (first EGL device that works, else
    /// Mesa's surfaceless platform), creates a desktop-OpenGL context and makes it current.
    pub(crate) fn new() -> Result<Self, String> {
        let egl = egl()?;
        let context = create_context(&egl.api, egl.display)?;
        Ok(Self {
            egl,
            context,
            vendor: egl.vendor.clone(),
        })
    }

    /// The native context handle, as a number.
    pub(crate) fn handle(&self) -> usize {
        self.context as usize
    }

    /// Makes this context current on the calling thread.
    pub(crate) fn make_current(&self) -> Result<(), String> {
        // SAFETY: display and context are valid until drop; no surface is needed for FBO rendering.
        let ok = unsafe {
            (self.egl.api.make_current)(
                self.egl.display,
                ptr::null_mut(),
                ptr::null_mut(),
                self.context,
            )
        };
        if ok == 0 {
            // SAFETY: plain EGL query.
            let code = unsafe { (self.egl.api.get_error)() };
            return Err(format!("eglMakeCurrent failed (EGL error 0x{code:x})"));
        }
        Ok(())
    }

    /// The OpenGL version string of the current context (`glGetString(GL_VERSION)`).
    pub(crate) fn gl_version(&self) -> Option<String> {
        // SAFETY: eglGetProcAddress returns core GL entry points with Mesa (EGL_KHR_get_all_proc_addresses).
        let f = unsafe { (self.egl.api.get_proc_address)(c"glGetString".as_ptr()) };
        if f.is_null() {
            return None;
        }
        // SAFETY: f is glGetString; the context is current (called right after make_current).
        unsafe {
            let get: GlString = std::mem::transmute::<*mut c_void, GlString>(f);
            let s = get(GL_VERSION);
            (!s.is_null()).then(|| CStr::from_ptr(s.cast()).to_string_lossy().into_owned())
        }
    }
}

impl Drop for EglContextHandle {
    fn drop(&mut self) {
        // SAFETY: releases and destroys what new() created; errors at teardown are ignored.
        unsafe {
            let egl = self.egl;
            (egl.api.make_current)(
                egl.display,
                ptr::null_mut(),
                ptr::null_mut(),
                ptr::null_mut(),
            );
            (egl.api.destroy_context)(egl.display, self.context);
        }
        // The display stays initialised for the process's other and later renderers.
    }
}

/// Reads a C string, or `fallback` when it is null.
///
/// # Safety
/// `s` is null or points to a NUL-terminated string.
unsafe fn c_str_or(s: *const c_char, fallback: &str) -> String {
    if s.is_null() {
        fallback.to_owned()
    } else {
        // SAFETY: caller guarantees NUL termination.
        unsafe { CStr::from_ptr(s) }.to_string_lossy().into_owned()
    }
}

/// Opens and initialises a headless display: each EGL device in turn, then Mesa's surfaceless
/// platform.
fn open_display(api: &Api) -> Result<EglDisplay, String> {
    // SAFETY: eglGetProcAddress accepts any NUL-terminated name and returns null when unknown.
    let (query_devices, get_platform_display) = unsafe {
        (
            (api.get_proc_address)(c"eglQueryDevicesEXT".as_ptr()),
            (api.get_proc_address)(c"eglGetPlatformDisplayEXT".as_ptr()),
        )
    };
    if get_platform_display.is_null() {
        return Err("libEGL has no eglGetPlatformDisplayEXT (EGL_EXT_platform_base)".into());
    }
    // SAFETY: non-null pointers returned for these names have these prototypes.
    let get_platform_display: GetPlatformDisplay =
        unsafe { std::mem::transmute::<*mut c_void, GetPlatformDisplay>(get_platform_display) };
    let mut tried = Vec::new();
    if !query_devices.is_null() {
        // SAFETY: as above.
        let query_devices: QueryDevices =
            unsafe { std::mem::transmute::<*mut c_void, QueryDevices>(query_devices) };
        let mut devices = [ptr::null_mut(); 16];
        let mut n = 0;
        // SAFETY: the array holds 16 entries and we pass 16.
        let ok = unsafe { query_devices(devices.len() as EglInt, devices.as_mut_ptr(), &mut n) };
        if ok != 0 {
            for (i, &device) in devices.iter().take(n.max(0) as usize).enumerate() {
                // SAFETY: device comes from eglQueryDevicesEXT.
                let display =
                    unsafe { get_platform_display(EGL_PLATFORM_DEVICE_EXT, device, ptr::null()) };
                if let Some(d) = initialise(api, display) {
                    return Ok(d);
                }
                tried.push(format!("device {i}"));
            }
        }
    }
    // SAFETY: EGL_DEFAULT_DISPLAY (null) is valid for the surfaceless platform.
    let display = unsafe {
        get_platform_display(EGL_PLATFORM_SURFACELESS_MESA, ptr::null_mut(), ptr::null())
    };
    if let Some(d) = initialise(api, display) {
        return Ok(d);
    }
    tried.push("the surfaceless platform".into());
    Err(format!(
        "no EGL display could be initialised (tried {}); install {}",
        tried.join(", "),
        missing_library_hint()
    ))
}

/// Initialises `display`, or None when it is null or refuses.
fn initialise(api: &Api, display: EglDisplay) -> Option<EglDisplay> {
    if display.is_null() {
        return None;
    }
    let (mut major, mut minor) = (0, 0);
    // SAFETY: display is a non-null EGLDisplay.
    let ok = unsafe { (api.initialize)(display, &mut major, &mut minor) };
    // SAFETY: plain EGL query; clears the error state.
    let err = unsafe { (api.get_error)() };
    (ok != 0 && err == EGL_SUCCESS).then_some(display)
}

/// Chooses an RGBA8/D24/S8 config (dm_control's attributes) and creates a desktop GL context.
fn create_context(api: &Api, display: EglDisplay) -> Result<EglContext, String> {
    let attributes = [
        EGL_RED_SIZE,
        8,
        EGL_GREEN_SIZE,
        8,
        EGL_BLUE_SIZE,
        8,
        EGL_ALPHA_SIZE,
        8,
        EGL_DEPTH_SIZE,
        24,
        EGL_STENCIL_SIZE,
        8,
        EGL_COLOR_BUFFER_TYPE,
        EGL_RGB_BUFFER,
        EGL_SURFACE_TYPE,
        EGL_PBUFFER_BIT,
        EGL_RENDERABLE_TYPE,
        EGL_OPENGL_BIT,
        EGL_NONE,
    ];
    let mut config: EglConfig = ptr::null_mut();
    let mut n = 0;
    // SAFETY: attribute list is EGL_NONE-terminated; room for one config.
    let ok = unsafe { (api.choose_config)(display, attributes.as_ptr(), &mut config, 1, &mut n) };
    if ok == 0 || n < 1 {
        return Err("EGL offers no RGBA8 / depth 24 / stencil 8 OpenGL config".into());
    }
    // SAFETY: plain EGL calls on an initialised display.
    unsafe {
        if (api.bind_api)(EGL_OPENGL_API) == 0 {
            return Err("EGL cannot bind the desktop OpenGL API".into());
        }
        let context = (api.create_context)(display, config, ptr::null_mut(), ptr::null());
        if context.is_null() {
            let code = (api.get_error)();
            return Err(format!("eglCreateContext failed (EGL error 0x{code:x})"));
        }
        if (api.make_current)(display, ptr::null_mut(), ptr::null_mut(), context) == 0 {
            let code = (api.get_error)();
            (api.destroy_context)(display, context);
            return Err(format!(
                "eglMakeCurrent without a surface failed (EGL error 0x{code:x}; \
                 EGL_KHR_surfaceless_context missing?)"
            ));
        }
        Ok(context)
    }
}
