//! Two disjoint sets of this machine's CPUs, one for a test's cell and one for its attacker, as
//! a site's separate hosts would give them: an attacker on an edge computer of its own cannot
//! take the router's CPU, only send it what it can.
//!
//! Each set is a cpuset control group (cgroup v1's `cpuset` hierarchy, or cgroup v2 with the
//! `cpuset` controller), so a process placed in it takes all its threads along, and the threads
//! and processes it starts later stay in it. The cell gets the first CPUs, the attacker the
//! last `max(1, n/2)` of the `n` this process may use. Dropping the split moves this process
//! and whatever is left in the groups back to where this process was, and removes the groups.

use std::path::{Path, PathBuf};

/// The two groups (see the module documentation).
pub struct CpuSplit {
    /// Where this process was: what the drop moves back into.
    home: PathBuf,
    cell: PathBuf,
    attacker: PathBuf,
    /// The CPUs of each, as written to `cpuset.cpus`.
    pub cell_cpus: String,
    pub attacker_cpus: String,
}

/// Parses a kernel CPU list (`0-3,5`).
fn parse_cpus(list: &str) -> Result<Vec<u32>, String> {
    let mut cpus = Vec::new();
    for part in list.trim().split(',').filter(|p| !p.is_empty()) {
        let (a, b) = part.split_once('-').unwrap_or((part, part));
        let (a, b): (u32, u32) = (
            a.parse().map_err(|e| format!("cpu list {list:?}: {e}"))?,
            b.parse().map_err(|e| format!("cpu list {list:?}: {e}"))?,
        );
        cpus.extend(a..=b);
    }
    Ok(cpus)
}

fn join(cpus: &[u32]) -> String {
    cpus.iter()
        .map(u32::to_string)
        .collect::<Vec<_>>()
        .join(",")
}

fn write(path: &Path, value: &str) -> Result<(), String> {
    std::fs::write(path, value).map_err(|e| format!("write {value:?} to {}: {e}", path.display()))
}

fn read(path: &Path) -> Result<String, String> {
    std::fs::read_to_string(path).map_err(|e| format!("read {}: {e}", path.display()))
}

/// This process's cpuset group, and whether it is cgroup v1's.
fn own_group() -> Result<(PathBuf, bool), String> {
    let own = read(Path::new("/proc/self/cgroup"))?;
    let v1 = Path::new("/sys/fs/cgroup/cpuset");
    if v1.join("cpuset.cpus").is_file() {
        // Lines are `id:controllers:path`.
        let rel = own
            .lines()
            .find_map(|l| {
                let mut fields = l.splitn(3, ':').skip(1);
                let (controllers, path) = (fields.next()?, fields.next()?);
                controllers
                    .split(',')
                    .any(|c| c == "cpuset")
                    .then(|| path.trim_start_matches('/').to_string())
            })
            .ok_or("no cpuset line in /proc/self/cgroup")?;
        return Ok((v1.join(rel), true));
    }
    let v2 = Path::new("/sys/fs/cgroup");
    let controllers = read(&v2.join("cgroup.controllers")).unwrap_or_default();
    if !controllers.split_whitespace().any(|c| c == "cpuset") {
        return Err(
            "neither cgroup v1's cpuset hierarchy nor cgroup v2's cpuset controller is here".into(),
        );
    }
    let rel = own
        .lines()
        .find_map(|l| l.strip_prefix("0::"))
        .map(|p| p.trim_start_matches('/').to_string())
        .ok_or("no cgroup v2 line in /proc/self/cgroup")?;
    Ok((v2.join(rel), false))
}

impl CpuSplit {
    /// Makes the two groups, named after `tag` and this process. Fails with the reason where
    /// this machine or container cannot (fewer than 2 CPUs, no cpuset groups, no permission).
    pub fn new(tag: &str) -> Result<Self, String> {
        let (home, v1) = own_group()?;
        let cpus = parse_cpus(&read(&home.join("cpuset.effective_cpus"))?)?;
        if cpus.len() < 2 {
            return Err(format!("{} CPU here: nothing to split", cpus.len()));
        }
        let attacker_n = (cpus.len() / 2).max(1);
        let (cell_cpus, attacker_cpus) = cpus.split_at(cpus.len() - attacker_n);
        // A v2 group's children get a cpuset only where the parent hands the controller down;
        // a v2 group with processes cannot have children, so the groups go beside this one.
        let parent = if v1 {
            home.clone()
        } else {
            let parent = home.parent().ok_or("no parent group")?.to_path_buf();
            write(&parent.join("cgroup.subtree_control"), "+cpuset")?;
            parent
        };
        let name = |what: &str| parent.join(format!("urs-{tag}-{}-{what}", std::process::id()));
        let split = CpuSplit {
            home: home.clone(),
            cell: name("cell"),
            attacker: name("attacker"),
            cell_cpus: join(cell_cpus),
            attacker_cpus: join(attacker_cpus),
        };
        for (dir, cpus) in [
            (&split.cell, &split.cell_cpus),
            (&split.attacker, &split.attacker_cpus),
        ] {
            std::fs::create_dir(dir).map_err(|e| format!("mkdir {}: {e}", dir.display()))?;
            if v1 {
                let mems = read(&home.join("cpuset.effective_mems"))?;
                write(&dir.join("cpuset.mems"), mems.trim())?;
            }
            write(&dir.join("cpuset.cpus"), cpus)?;
        }
        Ok(split)
    }

    /// Moves process `pid` (all its threads) to the cell's CPUs.
    pub fn place_cell(&self, pid: u32) -> Result<(), String> {
        write(&self.cell.join("cgroup.procs"), &pid.to_string())
    }

    /// Moves this process (all its threads, and what it starts from now on) to the attacker's
    /// CPUs.
    pub fn place_self_as_attacker(&self) -> Result<(), String> {
        write(
            &self.attacker.join("cgroup.procs"),
            &std::process::id().to_string(),
        )
    }
}

impl Drop for CpuSplit {
    fn drop(&mut self) {
        for group in [&self.attacker, &self.cell] {
            for pid in read(&group.join("cgroup.procs"))
                .unwrap_or_default()
                .lines()
            {
                let _ = write(&self.home.join("cgroup.procs"), pid);
            }
            if let Err(e) = std::fs::remove_dir(group) {
                eprintln!("cannot remove cgroup {}: {e}", group.display());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_parse() {
        assert_eq!(parse_cpus("0-1\n").unwrap(), vec![0, 1]);
        assert_eq!(parse_cpus("0,2-4,7").unwrap(), vec![0, 2, 3, 4, 7]);
        assert!(parse_cpus("0-x").is_err());
        assert_eq!(join(&[0, 2, 3]), "0,2,3");
    }
}
