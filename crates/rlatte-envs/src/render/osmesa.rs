//! Headless OpenGL context over OSMesa (Mesa's off-screen rasteriser), loaded with dlopen.
//!
//! The fallback when EGL cannot start. The context draws into a small client-memory buffer of
//! our own; MuJoCo renders into its offscreen framebuffer object, so that buffer is never read.

use std::ffi::{c_char, c_void, CStr};

use std::sync::OnceLock;

use libloading::Library;

use super::gl_loader::{open_global, GlString, GL_VERSION};

type OsMesaContext = *mut c_void;

const OSMESA_RGBA: u32 = 0x1908;
const GL_UNSIGNED_BYTE: u32 = 0x1401;

type CreateContextExt = unsafe extern "C" fn(u32, i32, i32, i32, OsMesaContext) -> OsMesaContext;
type DestroyContext = unsafe extern "C" fn(OsMesaContext);
type MakeCurrent = unsafe extern "C" fn(OsMesaContext, *mut c_void, u32, i32, i32) -> u8;
type GetProcAddress = unsafe extern "C" fn(*const c_char) -> *mut c_void;

/// An OSMesa context, the buffer it is bound to, and the library that keeps both alive.
pub(crate) struct OsMesaContextHandle {
    make_current: MakeCurrent,
    destroy: DestroyContext,
    get_proc_address: GetProcAddress,
    context: OsMesaContext,
    buffer: Vec<u8>,
    width: i32,
    height: i32,
}

/// libOSMesa, loaded once and never closed (see the EGL backend on why).
static OSMESA: OnceLock<Result<Library, String>> = OnceLock::new();

/// The process's libOSMesa, loaded on first use.
fn osmesa_library() -> Result<&'static Library, String> {
    OSMESA
        .get_or_init(|| {
            open_global(&["libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"]).map_err(|e| {
                format!(
                    "cannot load libOSMesa ({e}); install {}",
                    missing_library_hint()
                )
            })
        })
        .as_ref()
        .map_err(Clone::clone)
}

/// What to install when libOSMesa is missing.
pub(crate) fn missing_library_hint() -> &'static str {
    "libOSMesa.so.8 (Debian/Ubuntu: apt-get install libosmesa6)"
}

impl OsMesaContextHandle {
    /// Loads libOSMesa, creates an RGBA context with depth 24 / stencil 8 (dm_control's sizes) and
    /// makes it current on a `width × height` buffer.
    pub(crate) fn new(width: usize, height: usize) -> Result<Self, String> {
        let lib = osmesa_library()?;
        // SAFETY: the symbol types match the OSMesa C prototypes.
        let (create, destroy, make_current, get_proc_address) = unsafe {
            macro_rules! sym {
                ($name:literal) => {
                    *lib.get(concat!($name, "\0").as_bytes())
                        .map_err(|e| format!("libOSMesa lacks {}: {e}", $name))?
                };
            }
            let c: CreateContextExt = sym!("OSMesaCreateContextExt");
            let d: DestroyContext = sym!("OSMesaDestroyContext");
            let m: MakeCurrent = sym!("OSMesaMakeCurrent");
            let g: GetProcAddress = sym!("OSMesaGetProcAddress");
            (c, d, m, g)
        };
        // SAFETY: valid format and bit depths; no share list.
        let context = unsafe { create(OSMESA_RGBA, 24, 8, 0, std::ptr::null_mut()) };
        if context.is_null() {
            return Err("OSMesaCreateContextExt returned no context".into());
        }
        let (width, height) = (width.max(1) as i32, height.max(1) as i32);
        let handle = Self {
            make_current,
            destroy,
            get_proc_address,
            context,
            buffer: vec![0; 4 * width as usize * height as usize],
            width,
            height,
        };
        handle.make_current()?;
        Ok(handle)
    }

    /// The native context handle, as a number.
    pub(crate) fn handle(&self) -> usize {
        self.context as usize
    }

    /// Makes this context current on the calling thread.
    pub(crate) fn make_current(&self) -> Result<(), String> {
        // SAFETY: buffer holds width*height RGBA u8 pixels and lives as long as the context.
        let ok = unsafe {
            (self.make_current)(
                self.context,
                self.buffer.as_ptr() as *mut c_void,
                GL_UNSIGNED_BYTE,
                self.width,
                self.height,
            )
        };
        if ok == 0 {
            return Err("OSMesaMakeCurrent failed".into());
        }
        Ok(())
    }

    /// The OpenGL version string of the current context.
    pub(crate) fn gl_version(&self) -> Option<String> {
        // SAFETY: OSMesaGetProcAddress returns the GL entry point or null.
        let f = unsafe { (self.get_proc_address)(c"glGetString".as_ptr()) };
        if f.is_null() {
            return None;
        }
        // SAFETY: f is glGetString and the context is current.
        unsafe {
            let get: GlString = std::mem::transmute::<*mut c_void, GlString>(f);
            let s = get(GL_VERSION);
            (!s.is_null()).then(|| CStr::from_ptr(s.cast()).to_string_lossy().into_owned())
        }
    }
}

impl Drop for OsMesaContextHandle {
    fn drop(&mut self) {
        // SAFETY: destroys the context new() created; the buffer outlives this call.
        unsafe { (self.destroy)(self.context) };
    }
}
