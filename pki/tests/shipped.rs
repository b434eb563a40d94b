//! The shipped router and client configurations are what `urs pki` generates from the shipped
//! description of a site (`deploy/cell.example.json5`): change the description or the generator,
//! then regenerate them with
//!
//!     urs pki acl --cell-file deploy/cell.example.json5 -o deploy/zenoh/router-tls.json5
//!     urs pki client --cell-file deploy/cell.example.json5 --cell line1 --role worker --id gpu1 \
//!       -o deploy/zenoh/client-tls.json5
//!
//! (or run this test with `URS_REGENERATE=1`).

#![allow(clippy::unwrap_used)] // a helper outside #[test] functions may panic

use std::path::PathBuf;

use urs_pki::acl::{self, RouterFiles};
use urs_pki::{common_name, Role, Site};

fn deploy() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

fn check(name: &str, generated: &str) {
    let path = deploy().join("zenoh").join(name);
    if std::env::var_os("URS_REGENERATE").is_some() {
        std::fs::write(&path, generated).unwrap();
        return;
    }
    let shipped = std::fs::read_to_string(&path).unwrap();
    assert!(
        shipped == generated,
        "{} is not what `urs pki` generates from deploy/cell.example.json5: regenerate it (see this \
         test's doc)",
        path.display()
    );
}

#[test]
fn the_shipped_router_and_client_configs_are_generated_from_the_example_cell() {
    let site = Site::load(&deploy().join("cell.example.json5")).unwrap();
    let router =
        acl::router_config(&site, &RouterFiles::deployed(&site), "cell.example.json5").unwrap();
    check("router-tls.json5", &router);
    let cn = common_name("line1", Role::Worker, "gpu1").unwrap();
    let client = acl::client_config("/etc/urs/pki", &cn, &acl::router_endpoint(&site));
    check("client-tls.json5", &client);
    // Both cells are in the ACL, each only with its own keys.
    let acl = acl::access_control(&site).unwrap();
    for cell in ["line1", "line2"] {
        assert!(acl
            .subjects
            .iter()
            .any(|s| s.id == format!("{cell}.camera")));
    }
}
