//! Command-line options of the arm node (`urs node arm-bridge`).

use std::path::PathBuf;

use anyhow::Context;
use urs_arm_bridge::{ArmConfig, Driver};

/// Options of the arm-bridge; the defaults are [`ArmConfig::default`]'s.
#[derive(Debug, Clone, clap::Args)]
pub struct ArmArgs {
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// Arm id.
    #[arg(long, default_value = "arm0")]
    pub arm: String,
    /// Journal of executed commands and of the emergency stop (default: none, so exactly-once
    /// and a stop hold only within the process).
    #[arg(long)]
    pub journal: Option<PathBuf>,
    /// Bins: a JSON file with a list of poses (default: a row of bins at y = bin-row-y).
    #[arg(long)]
    pub bins_file: Option<PathBuf>,
    /// y of the default row of bins, metres.
    #[arg(long, default_value_t = 0.45)]
    pub bin_row_y_m: f64,
    /// x of the first default bin, metres.
    #[arg(long, default_value_t = 0.20)]
    pub bin_row_x0_m: f64,
    /// x of the last default bin, metres.
    #[arg(long, default_value_t = 0.60)]
    pub bin_row_x1_m: f64,
    /// Height of the release above a bin, metres.
    #[arg(long, default_value_t = 0.10)]
    pub release_height_m: f64,
    /// Length of the tool (gripper) along the flange axis, metres.
    #[arg(long, default_value_t = 0.15)]
    pub tool_m: f64,
    /// Height of the approach above a pick and of the retreat above a bin, metres.
    #[arg(long, default_value_t = 0.10)]
    pub approach_m: f64,
    /// Joint speed limit, rad/s (URScript's movej default).
    #[arg(long, default_value_t = 1.05)]
    pub joint_speed: f64,
    /// Joint acceleration limit, rad/s².
    #[arg(long, default_value_t = 1.4)]
    pub joint_accel: f64,
    /// The arm: the simulator, or a Universal Robots controller at --ur-host.
    #[arg(long, value_enum, default_value_t = DriverArg::Sim)]
    pub driver: DriverArg,
    /// Address of the UR controller (with --driver ur).
    #[arg(long, default_value = "127.0.0.1")]
    pub ur_host: String,
    /// The controller's secondary interface (URScript) port.
    #[arg(long, default_value_t = urs_arm::config::UR_SCRIPT_PORT)]
    pub ur_script_port: u16,
    /// The controller's RTDE port.
    #[arg(long, default_value_t = urs_arm::config::UR_RTDE_PORT)]
    pub ur_rtde_port: u16,
    /// Real seconds per simulated second of the simulator (0 = do not wait, only account
    /// simulated time).
    #[arg(long, default_value_t = 0.0)]
    pub time_scale: f64,
    /// Wait this long for the manifest of a decision's session, milliseconds.
    #[arg(long, default_value_t = 5_000)]
    pub manifest_wait_ms: u64,
    /// Ask the cell for a session's decision when its manifest has been known this long without
    /// one, milliseconds.
    #[arg(long, default_value_t = 10_000)]
    pub await_first_ms: u64,
    /// The longest time between two asks for a missing decision, milliseconds.
    #[arg(long, default_value_t = 60_000)]
    pub await_max_ms: u64,
    /// Stop asking for a session's decision this long after its manifest, milliseconds.
    #[arg(long, default_value_t = 1_800_000)]
    pub await_give_up_ms: u64,
    /// Objects a bin takes before it must be emptied (default: no limit): a pick into a full
    /// bin is rejected until `urs bins empty <bin>` says it was emptied. Counted in the journal.
    #[arg(long)]
    pub bin_capacity: Option<u64>,
}

/// Which arm the bridge drives ([`Driver`] on the command line).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DriverArg {
    /// The simulated arm.
    Sim,
    /// A Universal Robots controller (URScript on the secondary interface, state over RTDE).
    Ur,
}

impl From<DriverArg> for Driver {
    fn from(d: DriverArg) -> Self {
        match d {
            DriverArg::Sim => Driver::Sim,
            DriverArg::Ur => Driver::Ur,
        }
    }
}

impl ArmArgs {
    /// The node's configuration, with the bins file read (once, here) into it and the planner's
    /// limits checked; the cell and arm must be valid ids.
    pub fn into_config(self) -> anyhow::Result<ArmConfig> {
        urs_protocol::keys::validate_id("cell", &self.cell)?;
        urs_protocol::keys::validate_id("arm", &self.arm)?;
        let config = ArmConfig {
            cell: self.cell,
            arm: self.arm,
            journal: self.journal,
            bins_file: self.bins_file,
            bins: None,
            bin_row_y_m: self.bin_row_y_m,
            bin_row_x0_m: self.bin_row_x0_m,
            bin_row_x1_m: self.bin_row_x1_m,
            release_height_m: self.release_height_m,
            tool_m: self.tool_m,
            approach_m: self.approach_m,
            joint_speed: self.joint_speed,
            joint_accel: self.joint_accel,
            workspace: urs_arm::Workspace::default(),
            driver: self.driver.into(),
            ur_host: self.ur_host,
            ur_script_port: self.ur_script_port,
            ur_rtde_port: self.ur_rtde_port,
            time_scale: self.time_scale,
            manifest_wait_ms: self.manifest_wait_ms,
            await_first_ms: self.await_first_ms,
            await_max_ms: self.await_max_ms,
            await_give_up_ms: self.await_give_up_ms,
            bin_capacity: self.bin_capacity,
        }
        .resolve()
        .context("arm-bridge options")?;
        config.planner().context("arm-bridge options")?;
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flag_defaults_are_the_config_defaults() {
        let args: ArmArgs = crate::args::parse_args(&[]).unwrap();
        assert_eq!(args.into_config().unwrap(), ArmConfig::default());
        let args: ArmArgs = crate::args::parse_args(&[
            "--cell",
            "c1",
            "--tool-m",
            "0.2",
            "--driver",
            "ur",
            "--manifest-wait-ms",
            "10",
            "--await-first-ms",
            "20",
        ])
        .unwrap();
        let config = args.into_config().unwrap();
        assert_eq!(config.cell, "c1");
        assert_eq!(config.tool_m, 0.2);
        assert_eq!(config.driver, Driver::Ur);
        assert_eq!(config.manifest_wait_ms, 10);
        assert_eq!(config.await_first_ms, 20);
        let args: ArmArgs = crate::args::parse_args(&["--joint-speed", "0"]).unwrap();
        assert!(args.into_config().is_err());
    }

    #[test]
    fn the_bins_file_is_read_into_the_config() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bins.json");
        std::fs::write(&path, r#"[{"x_m":0.3,"y_m":0.4,"z_m":0.1,"yaw_rad":0.0}]"#).unwrap();
        let p = path.display().to_string();
        let args: ArmArgs = crate::args::parse_args(&["--bins-file", &p]).unwrap();
        let config = args.into_config().unwrap();
        assert_eq!(config.bins.as_ref().map(Vec::len), Some(1));
        let args: ArmArgs =
            crate::args::parse_args(&["--bins-file", "/nonexistent/bins.json"]).unwrap();
        assert!(args.into_config().is_err());
    }
}
