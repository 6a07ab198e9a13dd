use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = echovla::cli::Cli::parse();
    match echovla::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
