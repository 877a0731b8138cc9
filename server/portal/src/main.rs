fn main() -> std::process::ExitCode {
    portal::cli::run()
}
