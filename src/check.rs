//! Range checks for the numbers in the configuration, the plan and the learned state.
//!
//! Every numeric key has a documented inclusive range (`config/staygo.toml` gives each key's; a test
//! holds the code to it). A value outside it is refused at load with one line naming the key, so a
//! typo such as `connect_timeout_s = 1e308` or `acceleration = 1e-300` can neither panic (a
//! duration too large for `Duration`) nor fly a mission of 10¹⁵² seconds.

/// `Err` is `(key, problem)`; callers put the section and the file in front.
pub type Checked = Result<(), (&'static str, String)>;

/// Shows a number as a person would write it: `1e308`, not 309 digits.
pub fn number(x: f64) -> String {
    if x != 0.0 && x.is_finite() && !(1e-4..1e7).contains(&x.abs()) { format!("{x:e}") } else { format!("{x}") }
}

/// `key`'s value `x` must be a finite number in `min..=max` (`unit` follows the numbers, e.g. `" s"`).
pub fn float(key: &'static str, x: f64, min: f64, max: f64, unit: &str) -> Checked {
    if x.is_finite() && (min..=max).contains(&x) {
        Ok(())
    } else {
        Err((key, format!("{}{unit} is out of range {}..={}{unit}", number(x), number(min), number(max))))
    }
}

/// [`float`] for an `f32` key (the RL agents' rates and coefficients).
pub fn float32(key: &'static str, x: f32, min: f64, max: f64, unit: &str) -> Checked {
    // Through its shortest decimal form, so that `1e30` is shown as written, not widened.
    let widened = x.to_string().parse::<f64>().unwrap_or(f64::NAN);
    float(key, widened, min, max, unit)
}

/// `key`'s whole-number value `n` must be in `min..=max`.
pub fn whole(key: &'static str, n: u64, min: u64, max: u64, unit: &str) -> Checked {
    if (min..=max).contains(&n) { Ok(()) } else { Err((key, format!("{n}{unit} is out of range {min}..={max}{unit}"))) }
}

/// [`whole`] for a `usize` key.
pub fn count(key: &'static str, n: usize, min: u64, max: u64, unit: &str) -> Checked {
    whole(key, n as u64, min, max, unit)
}

/// Where `value` holds a number that is not finite (NaN or infinite), as a path such as
/// `agent.q.params[1203]`; `None` if every number is finite.
///
/// A learner that diverged holds NaN, which JSON cannot say: `serde_json` writes it as `null`, and
/// the state file then cannot be read back. This walks the value as serde sees it, without writing
/// anything, so the agent can refuse to save such a state and keep the last good one.
pub fn first_non_finite<T: serde::Serialize + ?Sized>(value: &T) -> Option<String> {
    let mut walker = finite::Walker::default();
    match value.serialize(&mut walker) {
        Err(finite::Found) => Some(walker.path()),
        Ok(()) => None,
    }
}

mod finite {
    use serde::ser::{self, Serialize};

    /// Stops the walk: a non-finite number was found where [`Walker::path`] says.
    #[derive(Debug)]
    pub struct Found;

    impl std::fmt::Display for Found {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("a number that is not finite")
        }
    }

    impl std::error::Error for Found {}

    impl ser::Error for Found {
        fn custom<T: std::fmt::Display>(_: T) -> Self {
            Found
        }
    }

    /// The path walked so far: field names and sequence indices.
    #[derive(Default)]
    pub struct Walker {
        path: Vec<String>,
    }

    impl Walker {
        pub fn path(&self) -> String {
            let mut shown = String::new();
            for part in &self.path {
                if part.starts_with('[') || shown.is_empty() {
                    shown.push_str(part);
                } else {
                    shown.push('.');
                    shown.push_str(part);
                }
            }
            if shown.is_empty() { "the top level".into() } else { shown }
        }

        fn float(&mut self, x: f64) -> Result<(), Found> {
            if x.is_finite() { Ok(()) } else { Err(Found) }
        }

        /// Walks `value` under path segment `part`; the segment stays if something was found.
        fn under<T: Serialize + ?Sized>(&mut self, part: String, value: &T) -> Result<(), Found> {
            self.path.push(part);
            value.serialize(&mut *self)?;
            self.path.pop();
            Ok(())
        }
    }

    /// A sequence, tuple or map being walked, counting its elements.
    pub struct Compound<'a> {
        walker: &'a mut Walker,
        index: usize,
    }

    impl Compound<'_> {
        fn element<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), Found> {
            let part = format!("[{}]", self.index);
            self.index += 1;
            self.walker.under(part, value)
        }
    }

    macro_rules! ignore {
        ($($name:ident: $t:ty),*) => {
            $(fn $name(self, _: $t) -> Result<(), Found> { Ok(()) })*
        };
    }

    impl<'a> ser::Serializer for &'a mut Walker {
        type Ok = ();
        type Error = Found;
        type SerializeSeq = Compound<'a>;
        type SerializeTuple = Compound<'a>;
        type SerializeTupleStruct = Compound<'a>;
        type SerializeTupleVariant = Compound<'a>;
        type SerializeMap = Compound<'a>;
        type SerializeStruct = Compound<'a>;
        type SerializeStructVariant = Compound<'a>;

        ignore!(serialize_bool: bool, serialize_i8: i8, serialize_i16: i16, serialize_i32: i32, serialize_i64: i64,
            serialize_u8: u8, serialize_u16: u16, serialize_u32: u32, serialize_u64: u64, serialize_char: char,
            serialize_str: &str, serialize_bytes: &[u8], serialize_unit_struct: &'static str);

        fn serialize_f32(self, x: f32) -> Result<(), Found> {
            self.float(f64::from(x))
        }
        fn serialize_f64(self, x: f64) -> Result<(), Found> {
            self.float(x)
        }
        fn serialize_none(self) -> Result<(), Found> {
            Ok(())
        }
        fn serialize_some<T: Serialize + ?Sized>(self, value: &T) -> Result<(), Found> {
            value.serialize(self)
        }
        fn serialize_unit(self) -> Result<(), Found> {
            Ok(())
        }
        fn serialize_unit_variant(self, _: &'static str, _: u32, _: &'static str) -> Result<(), Found> {
            Ok(())
        }
        fn serialize_newtype_struct<T: Serialize + ?Sized>(self, _: &'static str, value: &T) -> Result<(), Found> {
            value.serialize(self)
        }
        fn serialize_newtype_variant<T: Serialize + ?Sized>(
            self,
            _: &'static str,
            _: u32,
            variant: &'static str,
            value: &T,
        ) -> Result<(), Found> {
            self.under(variant.to_string(), value)
        }
        fn serialize_seq(self, _: Option<usize>) -> Result<Compound<'a>, Found> {
            Ok(Compound { walker: self, index: 0 })
        }
        fn serialize_tuple(self, _: usize) -> Result<Compound<'a>, Found> {
            Ok(Compound { walker: self, index: 0 })
        }
        fn serialize_tuple_struct(self, _: &'static str, _: usize) -> Result<Compound<'a>, Found> {
            Ok(Compound { walker: self, index: 0 })
        }
        fn serialize_tuple_variant(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
            _: usize,
        ) -> Result<Compound<'a>, Found> {
            Ok(Compound { walker: self, index: 0 })
        }
        fn serialize_map(self, _: Option<usize>) -> Result<Compound<'a>, Found> {
            Ok(Compound { walker: self, index: 0 })
        }
        fn serialize_struct(self, _: &'static str, _: usize) -> Result<Compound<'a>, Found> {
            Ok(Compound { walker: self, index: 0 })
        }
        fn serialize_struct_variant(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
            _: usize,
        ) -> Result<Compound<'a>, Found> {
            Ok(Compound { walker: self, index: 0 })
        }
    }

    impl ser::SerializeSeq for Compound<'_> {
        type Ok = ();
        type Error = Found;
        fn serialize_element<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), Found> {
            self.element(value)
        }
        fn end(self) -> Result<(), Found> {
            Ok(())
        }
    }

    impl ser::SerializeTuple for Compound<'_> {
        type Ok = ();
        type Error = Found;
        fn serialize_element<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), Found> {
            self.element(value)
        }
        fn end(self) -> Result<(), Found> {
            Ok(())
        }
    }

    impl ser::SerializeTupleStruct for Compound<'_> {
        type Ok = ();
        type Error = Found;
        fn serialize_field<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), Found> {
            self.element(value)
        }
        fn end(self) -> Result<(), Found> {
            Ok(())
        }
    }

    impl ser::SerializeTupleVariant for Compound<'_> {
        type Ok = ();
        type Error = Found;
        fn serialize_field<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), Found> {
            self.element(value)
        }
        fn end(self) -> Result<(), Found> {
            Ok(())
        }
    }

    impl ser::SerializeMap for Compound<'_> {
        type Ok = ();
        type Error = Found;
        fn serialize_key<T: Serialize + ?Sized>(&mut self, key: &T) -> Result<(), Found> {
            key.serialize(&mut *self.walker)
        }
        fn serialize_value<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), Found> {
            self.element(value)
        }
        fn end(self) -> Result<(), Found> {
            Ok(())
        }
    }

    impl ser::SerializeStruct for Compound<'_> {
        type Ok = ();
        type Error = Found;
        fn serialize_field<T: Serialize + ?Sized>(&mut self, key: &'static str, value: &T) -> Result<(), Found> {
            self.walker.under(key.to_string(), value)
        }
        fn end(self) -> Result<(), Found> {
            Ok(())
        }
    }

    impl ser::SerializeStructVariant for Compound<'_> {
        type Ok = ();
        type Error = Found;
        fn serialize_field<T: Serialize + ?Sized>(&mut self, key: &'static str, value: &T) -> Result<(), Found> {
            self.walker.under(key.to_string(), value)
        }
        fn end(self) -> Result<(), Found> {
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_inclusive_and_refuse_what_is_not_a_number() {
        assert_eq!(float("t", 5.0, 0.1, 5.0, " s"), Ok(()));
        assert_eq!(float("t", 0.1, 0.1, 5.0, " s"), Ok(()));
        assert_eq!(float("t", 1e308, 0.1, 86400.0, " s"), Err(("t", "1e308 s is out of range 0.1..=86400 s".into())));
        assert_eq!(float("a", 1e-300, 0.1, 20.0, ""), Err(("a", "1e-300 is out of range 0.1..=20".into())));
        assert!(float("t", f64::NAN, 0.0, 1.0, "").is_err());
        assert!(float("t", f64::INFINITY, 0.0, f64::MAX, "").is_err());
        assert_eq!(whole("n", 0, 1, 10, ""), Err(("n", "0 is out of range 1..=10".into())));
        assert_eq!(count("n", 10, 1, 10, " missions"), Ok(()));
        assert_eq!(float32("lr", 1e30, 1e-9, 1.0, ""), Err(("lr", "1e30 is out of range 1e-9..=1".into())));
    }

    #[test]
    fn non_finite_numbers_are_found_with_their_path() {
        #[derive(serde::Serialize)]
        struct Net {
            name: String,
            layers: Vec<Vec<f32>>,
            rate: Option<f64>,
        }
        #[derive(serde::Serialize)]
        struct State {
            version: u32,
            agent: Option<Net>,
        }
        let net = |x: f32| Net { name: "q".into(), layers: vec![vec![1.0, 2.0], vec![3.0, x]], rate: Some(0.1) };
        assert_eq!(first_non_finite(&State { version: 1, agent: Some(net(4.0)) }), None);
        assert_eq!(first_non_finite(&State { version: 1, agent: None }), None);
        assert_eq!(
            first_non_finite(&State { version: 1, agent: Some(net(f32::NAN)) }),
            Some("agent.layers[1][1]".into())
        );
        let mut bad = net(1.0);
        bad.rate = Some(f64::INFINITY);
        assert_eq!(first_non_finite(&State { version: 1, agent: Some(bad) }), Some("agent.rate".into()));
        assert_eq!(first_non_finite(&f64::NAN), Some("the top level".into()));
        let map: std::collections::BTreeMap<&str, f64> = [("a", 1.0), ("b", f64::NEG_INFINITY)].into();
        assert_eq!(first_non_finite(&map), Some("[1]".into()));
    }
}
