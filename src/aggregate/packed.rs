//! Weight vectors in vgloc's JSON files (head files, database sidecars) as base64 of their
//! little-endian float32 bytes, `"f32le:…"`: exact, 5.3 bytes a weight where numbers as text
//! took 11 (29 pretty-printed, one per line), and read back without parsing decimals. A
//! transformer head of 9.6 M weights was 276 MB of JSON. Files written before are still read:
//! a JSON array of numbers is accepted too.

use base64::engine::general_purpose::STANDARD;
use base64::Engine as _;
use serde::de::{self, SeqAccess, Visitor};
use serde::{Deserializer, Serializer};
use std::fmt;

const TAG: &str = "f32le:";

/// Writes `v` packed (serde's `serialize_with`).
pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    s.serialize_str(&format!("{TAG}{}", STANDARD.encode(bytes)))
}

/// Reads a packed vector or an array of numbers (serde's `deserialize_with`).
pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
    d.deserialize_any(PackedOrNumbers)
}

struct PackedOrNumbers;

impl<'de> Visitor<'de> for PackedOrNumbers {
    type Value = Vec<f32>;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "weights as \"{TAG}<base64>\" or an array of numbers")
    }

    fn visit_str<E: de::Error>(self, s: &str) -> Result<Vec<f32>, E> {
        let body = s
            .strip_prefix(TAG)
            .ok_or_else(|| E::custom(format!("packed weights must start with {TAG:?}")))?;
        let bytes = STANDARD
            .decode(body)
            .map_err(|e| E::custom(format!("packed weights: {e}")))?;
        if !bytes.len().is_multiple_of(4) {
            return Err(E::custom(format!(
                "packed weights of {} bytes are not whole float32s",
                bytes.len()
            )));
        }
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f32>, A::Error> {
        let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0));
        while let Some(x) = seq.next_element::<f32>()? {
            v.push(x);
        }
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use serde::{Deserialize, Serialize};

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct W(#[serde(with = "super")] Vec<f32>);

    #[test]
    fn packed_weights_round_trip_exactly_and_old_arrays_are_read() {
        let v = vec![0.1f32, -3.5e-20, f32::MAX, 1.0 / 3.0, -0.0];
        let json = serde_json::to_string(&W(v.clone())).unwrap();
        assert!(json.starts_with("\"f32le:"), "{json}");
        let back: W = serde_json::from_str(&json).unwrap();
        assert_eq!(
            back.0.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        let old: W = serde_json::from_str("[0.5, -2, 3e-3]").unwrap();
        assert_eq!(old.0, vec![0.5, -2.0, 3e-3]);
        assert_eq!(
            serde_json::from_str::<W>("\"f32le:\"").unwrap().0,
            Vec::<f32>::new()
        );
        for (bad, why) in [
            ("\"AAAAAA==\"", "must start with"),
            ("\"f32le:!!\"", "packed weights:"),
            ("\"f32le:AAA=\"", "not whole float32s"),
            ("{\"a\": 1}", "an array of numbers"),
            ("[1, \"x\"]", "invalid type"),
        ] {
            let e = serde_json::from_str::<W>(bad).unwrap_err().to_string();
            assert!(e.contains(why), "{bad}: {e}");
        }
    }
}
