//! Hosts as Linux network namespaces, for the multi-host tests: each host is a namespace with one
//! veth link (`eth0`, 10.77.0.x/24) to a bridge that lives in a namespace of its own (the
//! switch), so nothing is added to the machine's own network namespace. Links can be cut
//! (`ip link set down`) and throttled (`tc tbf`) from the switch side. Everything is removed when
//! the [`Hosts`] value is dropped (processes still in a namespace are killed first).
//!
//! `tools/netns.sh` builds the same topology by hand, for trying a cell out.

use std::collections::BTreeMap;
use std::process::{Command, Stdio};

/// Address of the switch's subnet; host `i` (1-based, in the order given) is `10.77.0.<i>`.
pub const SUBNET: &str = "10.77.0";

/// Why the multi-host tests cannot run here (not root, no `ip`, namespaces refused), or `None`.
pub fn unavailable() -> Option<String> {
    static PROBES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = PROBES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let probe = format!("urs-probe-{}-{n}", std::process::id());
    match run("ip", &["netns", "add", &probe]) {
        Ok(()) => {
            let _ = run("ip", &["netns", "del", &probe]);
            None
        }
        Err(e) => Some(format!(
            "network namespaces are not available ({e}); the multi-host tests need root and iproute2"
        )),
    }
}

/// Why the multi-host tests cannot run here (None: they can); with `URS_REQUIRE_NETNS` set, a
/// reason is a failure instead of a skip.
pub fn skip_reason() -> Option<String> {
    let reason = unavailable()?;
    if std::env::var_os("URS_REQUIRE_NETNS").is_some() {
        panic!("{reason}");
    }
    Some(reason)
}

fn run(program: &str, args: &[&str]) -> Result<(), String> {
    let out = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("{program}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`{program} {}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// One host.
#[derive(Debug, Clone)]
pub struct Host {
    /// Short name (`router`, `cam`, ...).
    pub name: String,
    /// Its network namespace.
    pub ns: String,
    /// Its address.
    pub ip: String,
    /// Its link's name on the switch side.
    port: String,
}

/// A set of hosts on one switch.
#[derive(Debug)]
pub struct Hosts {
    switch: String,
    hosts: BTreeMap<String, Host>,
}

impl Hosts {
    /// Builds the switch and one namespace per name (names of at most 10 characters). `tag`
    /// keeps the namespaces of tests that run at once apart.
    pub fn build(tag: &str, names: &[&str]) -> Result<Self, String> {
        let prefix = format!("urs{}-{tag}", std::process::id() % 100_000);
        let switch = format!("{prefix}-sw");
        let mut hosts = Self {
            switch: switch.clone(),
            hosts: BTreeMap::new(),
        };
        run("ip", &["netns", "add", &switch])?;
        let sw = |args: &[&str]| {
            let mut v = vec!["-n", switch.as_str()];
            v.extend_from_slice(args);
            run("ip", &v)
        };
        sw(&["link", "add", "br0", "type", "bridge"])?;
        sw(&["link", "set", "br0", "up"])?;
        sw(&["link", "set", "lo", "up"])?;
        for (i, name) in names.iter().enumerate() {
            if name.len() > 10 {
                return Err(format!("host name {name} is longer than 10 characters"));
            }
            let ns = format!("{prefix}-{name}");
            let port = format!("p-{name}");
            let ip = format!("{SUBNET}.{}", i + 1);
            run("ip", &["netns", "add", &ns])?;
            hosts.hosts.insert(
                name.to_string(),
                Host {
                    name: name.to_string(),
                    ns: ns.clone(),
                    ip: ip.clone(),
                    port: port.clone(),
                },
            );
            // Both ends are made inside the switch's namespace; one is moved into the host.
            sw(&[
                "link", "add", &port, "type", "veth", "peer", "name", "eth0", "netns", &ns,
            ])?;
            sw(&["link", "set", &port, "master", "br0"])?;
            sw(&["link", "set", &port, "up"])?;
            let host = |args: &[&str]| {
                let mut v = vec!["-n", ns.as_str()];
                v.extend_from_slice(args);
                run("ip", &v)
            };
            host(&["addr", "add", &format!("{ip}/24"), "dev", "eth0"])?;
            host(&["link", "set", "eth0", "up"])?;
            host(&["link", "set", "lo", "up"])?;
        }
        Ok(hosts)
    }

    /// The host of this name.
    pub fn host(&self, name: &str) -> &Host {
        match self.hosts.get(name) {
            Some(h) => h,
            None => panic!("no host {name}"),
        }
    }

    /// A command that runs `program` inside host `name`'s namespace.
    pub fn command(&self, name: &str, program: &std::path::Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.host(name).ns]).arg(program);
        c
    }

    /// Cuts host `name`'s link (as a pulled cable: no packet passes, no connection is reset).
    pub fn link_down(&self, name: &str) -> Result<(), String> {
        let port = self.host(name).port.clone();
        run("ip", &["-n", &self.switch, "link", "set", &port, "down"])
    }

    /// Restores host `name`'s link.
    pub fn link_up(&self, name: &str) -> Result<(), String> {
        let port = self.host(name).port.clone();
        run("ip", &["-n", &self.switch, "link", "set", &port, "up"])
    }

    /// Limits host `name`'s link to `rate` (tc syntax, e.g. `20mbit`) in both directions, with a
    /// token bucket whose queue holds `latency` (e.g. `200ms`) of traffic.
    pub fn limit(&self, name: &str, rate: &str, latency: &str) -> Result<(), String> {
        let h = self.host(name);
        let tbf = [
            "qdisc", "add", "dev", "", "root", "tbf", "rate", rate, "burst", "64kb", "latency",
            latency,
        ];
        let mut toward_host = tbf;
        toward_host[3] = &h.port;
        let mut from_host = tbf;
        from_host[3] = "eth0";
        let mut a = vec!["netns", "exec", self.switch.as_str(), "tc"];
        a.extend_from_slice(&toward_host);
        run("ip", &a)?;
        let mut b = vec!["netns", "exec", h.ns.as_str(), "tc"];
        b.extend_from_slice(&from_host);
        run("ip", &b)
    }

    /// Packets the token bucket of host `name`'s link dropped (both directions): the kernel's own
    /// count, so a test can tell "throttled" from "lost".
    pub fn tc_drops(&self, name: &str) -> Result<u64, String> {
        let h = self.host(name);
        let mut total = 0;
        for (ns, dev) in [(&self.switch, &h.port), (&h.ns, &"eth0".to_string())] {
            let out = Command::new("ip")
                .args(["netns", "exec", ns, "tc", "-s", "qdisc", "show", "dev", dev])
                .output()
                .map_err(|e| e.to_string())?;
            let text = String::from_utf8_lossy(&out.stdout);
            // "... Sent 123 bytes 4 pkt (dropped 0, overlimits 2 requeues 0)"
            for part in text.split("(dropped ").skip(1) {
                let n = part
                    .split(|c: char| !c.is_ascii_digit())
                    .next()
                    .unwrap_or("0");
                total += n.parse::<u64>().unwrap_or(0);
            }
        }
        Ok(total)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for h in self.hosts.values() {
            if let Ok(out) = Command::new("ip").args(["netns", "pids", &h.ns]).output() {
                for pid in String::from_utf8_lossy(&out.stdout).split_whitespace() {
                    let _ = run("kill", &["-9", pid]);
                }
            }
            let _ = run("ip", &["netns", "del", &h.ns]);
        }
        let _ = run("ip", &["netns", "del", &self.switch]);
    }
}
