//! Command-line options of `urs replay`.

use urs_replay::{Rate, ReplayOptions};

/// Options of a replay; the defaults are [`ReplayOptions::default`]'s.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// Speed: a factor of recorded time (1.0, 2.0, ...) or `max`.
    #[arg(long, default_value = "1.0")]
    pub rate: Rate,
    /// Start over at the end, until interrupted.
    #[arg(long = "loop")]
    pub repeat: bool,
    /// Only keys matching this key expression (repeatable; default: everything).
    #[arg(long = "keys", value_name = "KEYEXPR")]
    pub keys: Vec<String>,
    /// Skip keys matching this key expression (repeatable).
    #[arg(long = "exclude", value_name = "KEYEXPR")]
    pub exclude: Vec<String>,
    /// Skip this many seconds from the start of the recording.
    #[arg(long, default_value_t = 0.0)]
    pub start_s: f64,
    /// Replay this many seconds at most.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Publish under another cell: `--remap-cell old=new`.
    #[arg(long)]
    pub remap_cell: Option<String>,
    /// Wait for Enter before each message (step mode).
    #[arg(long)]
    pub step: bool,
}

impl ReplayArgs {
    /// The replay's options.
    pub fn into_options(self) -> ReplayOptions {
        ReplayOptions {
            rate: self.rate,
            repeat: self.repeat,
            keys: self.keys,
            exclude: self.exclude,
            start_s: self.start_s,
            duration_s: self.duration_s,
            remap_cell: self.remap_cell,
            step: self.step,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_defaults_are_the_option_defaults() {
        let args: ReplayArgs = crate::args::parse_args(&[]).unwrap();
        assert_eq!(args.into_options(), ReplayOptions::default());
        assert!(crate::args::parse_args::<ReplayArgs>(&["--rate", "0"]).is_err());
    }
}
