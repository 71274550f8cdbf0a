//! `cargo xtask <command> [args]`: parses only the command name; the
//! arguments of every rlatte command go to the `rlatte` binary unchanged.

use std::ffi::OsString;
use std::process::ExitCode;

use xtask::commands;

fn main() -> ExitCode {
    let mut args = std::env::args_os().skip(1);
    let Some(command) = args.next() else {
        eprint!("{}", commands::HELP);
        return ExitCode::from(2);
    };
    let rest: Vec<OsString> = args.collect();
    let root = commands::workspace_root();
    let result = match command.to_str() {
        Some("-h" | "--help" | "help") => {
            print!("{}", commands::HELP);
            Ok(0)
        }
        Some("setup") if rest.is_empty() => commands::setup(&root).map(|_| 0),
        Some("setup") => {
            eprintln!("cargo xtask setup takes no arguments\n\n{}", commands::HELP);
            Ok(2)
        }
        Some("test") => commands::test(&root, &rest),
        _ => commands::rlatte(&root, &command, &rest),
    };
    match result {
        Ok(code) => ExitCode::from(u8::try_from(code).unwrap_or(1)),
        Err(e) => {
            // A SetupError's text already carries its cause and what to do.
            match e.downcast_ref::<xtask::SetupError>() {
                Some(setup_error) => eprintln!("error: {setup_error}"),
                None => eprintln!("error: {e:#}"),
            }
            ExitCode::FAILURE
        }
    }
}
