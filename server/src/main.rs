fn main() -> std::process::ExitCode {
    mendcell::cli::main()
}
