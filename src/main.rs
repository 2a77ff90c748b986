fn main() -> std::process::ExitCode {
    cptrl::cli::main()
}
