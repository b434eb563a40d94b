//! The command-line options of every node: clap lives here, in the `urs` binary, and each
//! options struct turns into its node's plain serde configuration (`into_config`).

pub mod arm;
pub mod bus;
pub mod camera;
pub mod consensus;
pub mod recorder;
pub mod replay;
pub mod worker;

/// Parses a command's options from command-line words (without the program name), so that code
/// building a node's options (the in-process cell, tests) gets exactly the binary's defaults.
pub fn parse_args<T: clap::Args>(argv: &[&str]) -> Result<T, clap::Error> {
    use clap::{FromArgMatches, Parser};
    #[derive(Parser)]
    struct Wrap<U: clap::Args> {
        #[command(flatten)]
        inner: U,
    }
    let mut full = vec!["urs"];
    full.extend_from_slice(argv);
    let matches = <Wrap<T> as clap::CommandFactory>::command().try_get_matches_from(full)?;
    Ok(Wrap::<T>::from_arg_matches(&matches)?.inner)
}
