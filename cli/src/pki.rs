//! `urs pki`: a site's CA, its per-role, per-cell certificates, and the router's ACL and client
//! configurations generated from one description of the cells (`deploy/cell.example.json5`).
//! The work is `urs_pki`'s; this is its command line.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::Context;
use clap::{Args, Subcommand};
use urs_pki::acl::{self, RouterFiles};
use urs_pki::{common_name, Ca, Role, Site, DEFAULT_CA_DAYS, DEFAULT_LEAF_DAYS};

/// What `urs pki` does.
#[derive(Debug, Subcommand)]
pub enum PkiCommand {
    /// Makes the CA of a router and its cells in --dir (ca.pem, ca-key.pem): once per router.
    /// Keep ca-key.pem offline; ca.pem goes to every host.
    Init {
        /// The (first) cell of the router; names the CA.
        #[arg(long)]
        cell: String,
        /// Where the PKI lives (created if needed).
        #[arg(long, default_value = ".")]
        dir: PathBuf,
        /// Validity in days.
        #[arg(long, default_value_t = DEFAULT_CA_DAYS)]
        days: u32,
        /// Replace an existing CA (every certificate it issued stops being trusted).
        #[arg(long)]
        force: bool,
    },
    /// Issues the certificate of one identity: common name <cell>.<role>.<id>, written as
    /// --dir/<cn>.pem and <cn>-key.pem. With --cell-file instead of --role: every identity of
    /// every cell of the description, and the router's (those not issued yet).
    Issue(IssueArgs),
    /// Prints the router's configuration for a description of its cells: TLS with mutual
    /// authentication and the access-control list (what deploy/zenoh/router-tls.json5 is).
    Acl {
        /// The description of the router's cells (JSON5, or TOML if it ends in .toml).
        #[arg(long)]
        cell_file: PathBuf,
        /// Where the router's certificates are on the router.
        #[arg(long, default_value = "/etc/urs/pki")]
        pki_dir: String,
        /// Write it here instead of standard output.
        #[arg(long, short)]
        output: Option<PathBuf>,
    },
    /// Prints a node's client configuration (TLS to the description's router, the identity's
    /// certificate from --pki-dir).
    Client {
        /// The description of the router's cells.
        #[arg(long)]
        cell_file: PathBuf,
        /// The cell.
        #[arg(long)]
        cell: String,
        /// camera, worker, consensus, arm, recorder, operator or observer.
        #[arg(long)]
        role: String,
        /// The identity (a worker's --id, an arm-bridge's --arm, any name otherwise).
        #[arg(long)]
        id: String,
        /// Where the node's certificates are on its host.
        #[arg(long, default_value = "/etc/urs/pki")]
        pki_dir: String,
        /// Write it here instead of standard output.
        #[arg(long, short)]
        output: Option<PathBuf>,
    },
}

/// Options of `urs pki issue`.
#[derive(Debug, Args)]
pub struct IssueArgs {
    /// camera, worker, consensus, arm, recorder, operator, observer or router.
    #[arg(long, required_unless_present = "cell_file")]
    pub role: Option<String>,
    /// The identity: a worker's --id, an arm-bridge's --arm, the router's name, any name for
    /// the others.
    #[arg(long, required_unless_present = "cell_file")]
    pub id: Option<String>,
    /// The cell.
    #[arg(long, required_unless_present = "cell_file")]
    pub cell: Option<String>,
    /// Every identity of this description instead.
    #[arg(long, conflicts_with_all = ["role", "id", "cell"])]
    pub cell_file: Option<PathBuf>,
    /// Subject alternative names (host names, IP addresses): the router's must hold every name
    /// or address nodes connect to.
    #[arg(long = "san")]
    pub sans: Vec<String>,
    /// The PKI folder (its CA, where the certificate goes).
    #[arg(long, default_value = ".")]
    pub dir: PathBuf,
    /// Validity in days.
    #[arg(long, default_value_t = DEFAULT_LEAF_DAYS)]
    pub days: u32,
}

fn write_or_print(text: &str, output: Option<&Path>) -> anyhow::Result<()> {
    match output {
        Some(path) => std::fs::write(path, text).with_context(|| path.display().to_string()),
        None => {
            print!("{text}");
            Ok(())
        }
    }
}

/// Runs one `urs pki` command.
pub fn run(cmd: PkiCommand) -> anyhow::Result<()> {
    let now = SystemTime::now();
    match cmd {
        PkiCommand::Init {
            cell,
            dir,
            days,
            force,
        } => {
            let path = Ca::cert_path(&dir);
            anyhow::ensure!(
                force || !path.exists(),
                "{} exists (a CA is made once per router; --force replaces it)",
                path.display()
            );
            Ca::generate(&cell, days, now)?.write(&dir)?;
            eprintln!(
                "CA for cell {cell}: {} (trusted by every host) and {} (keep it offline)",
                path.display(),
                Ca::key_path(&dir).display()
            );
        }
        PkiCommand::Issue(a) => {
            let ca = Ca::load(&a.dir)?;
            if let Some(file) = &a.cell_file {
                let site = Site::load(file)?;
                let issued = acl::issue_site(&ca, &site, &a.dir, a.days, now)?;
                for cn in &issued {
                    eprintln!("issued {cn}");
                }
                eprintln!(
                    "{} certificates issued in {}",
                    issued.len(),
                    a.dir.display()
                );
            } else {
                let (Some(role), Some(id), Some(cell)) = (a.role, a.id, a.cell) else {
                    anyhow::bail!("--role, --id and --cell, or --cell-file");
                };
                let role: Role = role.parse()?;
                anyhow::ensure!(
                    role != Role::Router || !a.sans.is_empty(),
                    "the router's certificate needs --san (every name or address nodes connect to)"
                );
                let leaf = ca.issue(&cell, role, &id, &a.sans, a.days, now)?;
                let (cert, key) = leaf.write(&a.dir)?;
                eprintln!(
                    "issued {}: {} and {}",
                    leaf.common_name,
                    cert.display(),
                    key.display()
                );
            }
        }
        PkiCommand::Acl {
            cell_file,
            pki_dir,
            output,
        } => {
            let site = Site::load(&cell_file)?;
            let files = RouterFiles {
                pki_dir,
                ..RouterFiles::deployed(&site)
            };
            let name = cell_file.file_name().map_or_else(
                || cell_file.display().to_string(),
                |n| n.to_string_lossy().into(),
            );
            write_or_print(
                &acl::router_config(&site, &files, &name)?,
                output.as_deref(),
            )?;
        }
        PkiCommand::Client {
            cell_file,
            cell,
            role,
            id,
            pki_dir,
            output,
        } => {
            let site = Site::load(&cell_file)?;
            let role: Role = role.parse()?;
            let spec = site
                .cell(&cell)
                .with_context(|| format!("{} has no cell {cell}", cell_file.display()))?;
            anyhow::ensure!(
                spec.members(role).iter().any(|m| m.id() == id),
                "{} has no {role} {id} in cell {cell}: the router's ACL would refuse it",
                cell_file.display()
            );
            let cn = common_name(&cell, role, &id)?;
            let text = acl::client_config(&pki_dir, &cn, &acl::router_endpoint(&site));
            write_or_print(&text, output.as_deref())?;
        }
    }
    Ok(())
}
