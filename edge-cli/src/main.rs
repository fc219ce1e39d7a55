use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = ivggt_cli::cli::Cli::parse();
    match ivggt_cli::dispatch(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e @ ivggt_cli::error::Error::Interrupted(_)) => {
            eprintln!("ivggt: {e}");
            ExitCode::from(130)
        }
        Err(e) => {
            eprintln!("ivggt: error: {e}");
            ExitCode::from(1)
        }
    }
}
