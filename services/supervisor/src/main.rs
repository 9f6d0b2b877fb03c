//! `occ`: the command line of occ. All logic lives in the `occ_supervisor` library.

fn main() -> std::process::ExitCode {
    occ_supervisor::main_entry()
}
