//! The `urs` command line as a library, so tests can run the demo in process.

pub mod args;
pub mod bench_session;
pub mod bins;
pub mod cell;
pub mod contact_sheet;
pub mod demo;
pub mod demo_shift;
pub mod pki;
pub mod scale;
pub mod transport;
pub mod view;
pub mod watch;
