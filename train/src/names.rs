//! The names of the settings' enums, taken from their serde derives: a flag's value, its
//! checkpoint JSON and its error message all use the one name serde defines (`rename_all` or
//! `rename`), so no enum restates its names by hand.
//!
//! [`named_by_serde!`](crate::named_by_serde) gives an enum [`Named`] and the `FromStr` that
//! clap parses its flag with (through [`parse`]).

use serde::de::value::{Error as ValueError, StrDeserializer};
use serde::de::{self, DeserializeOwned, Visitor};
use serde::{Deserializer, Serialize};
use std::cell::Cell;

/// A unit-variant enum whose serde names are its command-line values.
pub trait Named: Serialize + DeserializeOwned {
    /// What a value is called in the error for an unknown name: "unknown {WHAT} `x` (…)".
    const WHAT: &'static str;
}

/// `T`'s names, in declaration order (serde's list of variants).
pub fn names<T: Named>() -> &'static [&'static str] {
    let seen = Cell::new(None);
    // The derive hands its variants to `deserialize_enum` before it reads anything; the
    // capture then refuses, so the result is always an error.
    let _ = T::deserialize(VariantsOf(&seen));
    seen.get()
        .expect("`Named` is for enums with a serde derive")
}

/// The value named `s`, or the error "unknown {WHAT} `s` (name, name, …)".
pub fn parse<T: Named>(s: &str) -> Result<T, String> {
    T::deserialize(StrDeserializer::<ValueError>::new(s))
        .map_err(|_| format!("unknown {} `{s}` ({})", T::WHAT, names::<T>().join(", ")))
}

/// `value`'s name (as it appears in flags and JSON).
pub fn name<T: Named>(value: &T) -> &'static str {
    let json = serde_json::to_value(value).expect("a unit variant serializes");
    names::<T>()
        .iter()
        .find(|n| json.as_str() == Some(n))
        .expect("a unit variant serializes to one of its names")
}

/// Implements [`Named`] (`$what` in its error) and `FromStr` through [`parse`] for each enum.
#[macro_export]
macro_rules! named_by_serde {
    ($($ty:ty => $what:literal),+ $(,)?) => {$(
        impl $crate::names::Named for $ty {
            const WHAT: &'static str = $what;
        }

        impl ::std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> ::std::result::Result<Self, String> {
                $crate::names::parse(s)
            }
        }
    )+};
}

/// A deserializer that only records the variants a derived enum asks for.
struct VariantsOf<'a>(&'a Cell<Option<&'static [&'static str]>>);

impl<'de> Deserializer<'de> for VariantsOf<'_> {
    type Error = ValueError;

    fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, ValueError> {
        Err(de::Error::custom("not an enum"))
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _name: &'static str,
        variants: &'static [&'static str],
        _: V,
    ) -> Result<V::Value, ValueError> {
        self.0.set(Some(variants));
        Err(de::Error::custom("names only"))
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
        option unit unit_struct newtype_struct seq tuple tuple_struct map struct identifier
        ignored_any
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::actions::ActionRepr;
    use crate::config::{Generator, Variant};
    use crate::eval::EvalSplit;
    use crate::model::Pool;
    use crate::recipe::{DdimSpacing, EqWeighting, FlowTime, Normalization};
    use crate::schedule::BetaSchedule;
    use std::fmt::Debug;
    use std::str::FromStr;

    /// Every name parses to the value that serializes (to JSON) and is named as it.
    fn round_trips<T: Named + FromStr<Err = String> + PartialEq + Debug>() {
        for &n in names::<T>() {
            let v: T = n.parse().unwrap();
            assert_eq!(name(&v), n);
            assert_eq!(serde_json::to_value(&v).unwrap(), n);
            assert_eq!(serde_json::from_value::<T>(n.into()).unwrap(), v);
        }
        let upper = names::<T>()[0].to_uppercase();
        assert!(upper.parse::<T>().is_err(), "names are case-sensitive");
    }

    #[test]
    fn every_name_round_trips() {
        round_trips::<Pool>();
        round_trips::<ActionRepr>();
        round_trips::<Variant>();
        round_trips::<Generator>();
        round_trips::<BetaSchedule>();
        round_trips::<Normalization>();
        round_trips::<DdimSpacing>();
        round_trips::<EqWeighting>();
        round_trips::<FlowTime>();
        round_trips::<EvalSplit>();
    }

    /// The messages of the hand-written `FromStr`s these replaced, word for word.
    #[test]
    fn unknown_names_say_what_they_said() {
        let err = |r: Result<(), String>| r.unwrap_err();
        assert_eq!(
            err("x".parse::<Pool>().map(drop)),
            "unknown pool `x` (avg, spatial-softmax)"
        );
        assert_eq!(
            err("x".parse::<ActionRepr>().map(drop)),
            "unknown action representation `x` (absolute, delta)"
        );
        assert_eq!(
            err("x".parse::<Variant>().map(drop)),
            "unknown variant `x` (robot-frame, oc-vla, oc-vla+synth, oc-vla+equiv, oc-vla++)"
        );
        assert_eq!(
            err("x".parse::<Generator>().map(drop)),
            "unknown generator `x` (ddpm, flow)"
        );
        assert_eq!(
            err("x".parse::<BetaSchedule>().map(drop)),
            "unknown beta schedule `x` (cosine, linear)"
        );
        assert_eq!(
            err("x".parse::<Normalization>().map(drop)),
            "unknown normalization `x` (minmax, zscore)"
        );
        assert_eq!(
            err("x".parse::<DdimSpacing>().map(drop)),
            "unknown DDIM spacing `x` (leading, trailing, linspace)"
        );
        assert_eq!(
            err("x".parse::<EqWeighting>().map(drop)),
            "unknown L_eq weighting `x` (none, alpha-bar, snr-cap)"
        );
        assert_eq!(
            err("x".parse::<FlowTime>().map(drop)),
            "unknown flow time `x` (paper, pi0)"
        );
        assert_eq!(
            err("x".parse::<EvalSplit>().map(drop)),
            "unknown split `x` (heldout, train, all)"
        );
        assert_eq!(
            err("".parse::<Generator>().map(drop)),
            "unknown generator `` (ddpm, flow)"
        );
    }
}
