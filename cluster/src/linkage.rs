//! The linkage criterion is urs's one [`Linkage`] type, defined where it crosses the wire
//! (`urs_protocol`); this module maps it onto kodama's.

pub use urs_protocol::Linkage;

/// kodama's name of a linkage.
pub(crate) fn kodama_method(linkage: Linkage) -> kodama::Method {
    match linkage {
        Linkage::Ward => kodama::Method::Ward,
        Linkage::Average => kodama::Method::Average,
        Linkage::Complete => kodama::Method::Complete,
        Linkage::Single => kodama::Method::Single,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_protocol::UnknownName;

    #[test]
    fn names_round_trip() {
        for l in Linkage::ALL {
            assert_eq!(l.to_string().parse::<Linkage>().unwrap(), l);
            let json = serde_json::to_string(&l).unwrap();
            assert_eq!(json, format!("\"{l}\""));
            assert_eq!(serde_json::from_str::<Linkage>(&json).unwrap(), l);
        }
        assert!(matches!("Ward".parse::<Linkage>(), Err(UnknownName::Linkage(s)) if s == "Ward"));
        assert!(serde_json::from_str::<Linkage>("\"median\"").is_err());
    }
}
