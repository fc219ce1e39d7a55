use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    // Once per process, before any thread starts: lets the core's AMX kernels run where present.
    ivggt_cli::cpu::request_amx_tiles();
    let cli = ivggt_cli::cli::Cli::parse();
    match ivggt_cli::dispatch(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e @ ivggt_cli::error::Error::Interrupted(_)) => {
            eprintln!("ivggt: {e}");
            ExitCode::from(130)
        }
        Err(e @ ivggt_cli::error::Error::Usage(_)) => {
            eprintln!("ivggt: error: {e}");
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("ivggt: error: {e}");
            ExitCode::from(1)
        }
    }
}
