use clap::Parser;
use std::process::ExitCode;

// Training allocates and frees large tensors every step; mimalloc keeps that memory mapped
// instead of returning it to the kernel and faulting it back in.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    groundlab_worker::alloc::keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("GROUNDLAB_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        // Colour codes only for a terminal: Slurm task logs and redirected output stay text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    // The kernels switch is read deep inside the ops: a bad value is refused here, once.
    if let Err(e) = groundlab_worker::models::ops::Backend::from_env() {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    match groundlab_worker::cli::run(groundlab_worker::cli::Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        // `worker descriptions | head`: the reader has what it wanted.
        Err(e)
            if e.chain().any(|c| {
                c.downcast_ref::<std::io::Error>()
                    .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            }) =>
        {
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
