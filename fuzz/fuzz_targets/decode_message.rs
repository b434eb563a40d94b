//! Every message decoder on arbitrary bytes: an error or a valid message, never a panic, never an
//! allocation beyond the kind's size limit.
#![no_main]

use libfuzzer_sys::fuzz_target;
use urs_protocol::*;

fn one<M: Message>(bytes: &[u8]) {
    if let Ok(m) = decode::<M>(bytes) {
        assert!(m.validate().is_ok());
        // What decodes can be sent on.
        assert!(encode(&m).is_ok());
    }
}

fuzz_target!(|bytes: &[u8]| {
    let _ = peek_header(bytes);
    one::<SessionManifest>(bytes);
    one::<Frame>(bytes);
    one::<Features>(bytes);
    one::<Decision>(bytes);
    one::<SessionError>(bytes);
    one::<ArmCommand>(bytes);
    one::<ArmStatus>(bytes);
    one::<FrameRejected>(bytes);
    one::<EStop>(bytes);
    one::<ViewRequest>(bytes);
    one::<ViewReply>(bytes);
});
