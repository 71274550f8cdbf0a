//! Shared helpers of the two GL backends: loading a library into the global symbol namespace
//! (MuJoCo finds `eglGetProcAddress` / `OSMesaGetProcAddress` there with `dlsym`) and the one GL
//! query both backends make before MuJoCo touches the context.

use libloading::Library;

/// `GL_VERSION`, the name for `glGetString`.
pub(crate) const GL_VERSION: u32 = 0x1F02;

/// Prototype of `glGetString`.
pub(crate) type GlString = unsafe extern "C" fn(u32) -> *const u8;

/// Opens the first library of `names` that loads, with `RTLD_NOW | RTLD_GLOBAL`, so that MuJoCo's
/// own GL loader sees its symbols. Returns the last loader error when none loads.
pub(crate) fn open_global(names: &[&str]) -> Result<Library, String> {
    use libloading::os::unix::{Library as UnixLibrary, RTLD_GLOBAL, RTLD_NOW};
    let mut last = String::from("no library name given");
    for name in names {
        // SAFETY: loading a system GL library runs its initialisers, which have no preconditions.
        match unsafe { UnixLibrary::open(Some(name), RTLD_NOW | RTLD_GLOBAL) } {
            Ok(lib) => return Ok(lib.into()),
            Err(e) => last = e.to_string(),
        }
    }
    Err(last)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_library_is_an_error_naming_it() {
        let e = open_global(&["librlatte_no_such_gl.so.1"]).unwrap_err();
        assert!(e.contains("librlatte_no_such_gl.so.1"), "{e}");
        assert!(open_global(&[]).is_err());
    }
}
