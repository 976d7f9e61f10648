//! The `vgloc` binary.

fn main() -> std::process::ExitCode {
    match vgloc::cli::main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // A closed stdout (`vgloc ... | head`) is where the reader wanted to stop.
        Err(e) if is_broken_pipe(&e) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
