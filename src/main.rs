use clap::Parser;

fn main() -> std::process::ExitCode {
    // Before any thread starts (it writes the environment).
    echovla::threads::init();
    echovla::malloc::init();
    let cli = echovla::cli::Cli::parse();
    match echovla::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
