//! Times in the JSON API: UTC ISO 8601 with milliseconds (`2026-12-17T07:18:45.123Z`), the
//! same text as the CSV exports. Rust code keeps Unix milliseconds; only the wire form changes,
//! so `#[serde(with = "crate::time::iso")]` on an `i64` field (or `iso_opt` on an
//! `Option<i64>`) is all a field needs.

use chrono::{DateTime, SecondsFormat};
use serde::{Deserialize, Deserializer, Serializer, de::Error};

/// Unix milliseconds as UTC ISO 8601; times outside chrono's range (never stored) as epoch.
pub fn format(ms: i64) -> String {
    DateTime::from_timestamp_millis(ms).unwrap_or_default().to_rfc3339_opts(SecondsFormat::Millis, true)
}

/// Reads any RFC 3339 time (any offset) back to Unix milliseconds.
pub fn parse(s: &str) -> Result<i64, chrono::ParseError> {
    DateTime::parse_from_rfc3339(s).map(|t| t.timestamp_millis())
}

pub mod iso {
    use super::*;

    pub fn serialize<S: Serializer>(ms: &i64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&format(*ms))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<i64, D::Error> {
        let s = String::deserialize(d)?;
        parse(&s).map_err(|e| D::Error::custom(format_args!("{s:?} is not an ISO 8601 time: {e}")))
    }
}

pub mod iso_opt {
    use super::*;

    pub fn serialize<S: Serializer>(ms: &Option<i64>, s: S) -> Result<S::Ok, S::Error> {
        match ms {
            Some(ms) => s.serialize_str(&format(*ms)),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
        match Option::<String>::deserialize(d)? {
            Some(s) => parse(&s).map(Some).map_err(|e| D::Error::custom(format_args!("{s:?} is not an ISO 8601 time: {e}"))),
            None => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    struct T {
        #[serde(with = "iso")]
        at: i64,
        #[serde(with = "iso_opt", default)]
        maybe: Option<i64>,
    }

    #[test]
    fn round_trips_to_the_millisecond() {
        let t = T { at: 1_797_491_925_123, maybe: None };
        let json = serde_json::to_string(&t).unwrap();
        assert_eq!(json, r#"{"at":"2026-12-17T07:18:45.123Z","maybe":null}"#);
        assert_eq!(serde_json::from_str::<T>(&json).unwrap(), t);
        let other_zone: T = serde_json::from_str(r#"{"at":"2026-12-17T08:18:45.123+01:00","maybe":"1970-01-01T00:00:00.000Z"}"#).unwrap();
        assert_eq!(other_zone, T { at: 1_797_491_925_123, maybe: Some(0) });
    }

    #[test]
    fn refuses_what_is_not_a_time() {
        for bad in [r#"{"at":1797491925123}"#, r#"{"at":"yesterday"}"#, r#"{"at":"2026-13-01T00:00:00Z"}"#] {
            assert!(serde_json::from_str::<T>(bad).is_err(), "{bad}");
        }
    }
}
