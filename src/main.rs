//! The `vgloc` binary.

fn main() -> std::process::ExitCode {
    match vgloc::cli::main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
