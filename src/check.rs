//! Checks of the values read from files: the error they report, the trait every checked section
//! implements, and the range checks for the numbers in the configuration, the plan and the learned
//! state.
//!
//! Every numeric key has a documented inclusive range (`config/staygo.toml` gives each key's; a test
//! holds the code to it). A value outside it is refused at load with one line naming the key, so a
//! typo such as `connect_timeout_s = 1e308` or `acceleration = 1e-300` can neither panic (a
//! duration too large for `Duration`) nor fly a mission of 10¹⁵² seconds.

use std::borrow::Cow;
use std::fmt;

/// A value that cannot be used: where it is (`mavlink.connect_timeout_s`, `points[3].lat`) and
/// what is wrong with it.
///
/// A check names only what it knows, the key it looked at; each caller that holds the value inside
/// something bigger extends the path ([`within`](Self::within), [`at_index`](Self::at_index)), and
/// the file is put in front by whoever read it. Shown as `path: problem`, or the problem alone when
/// the value is the whole input.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    path: Vec<Segment>,
    problem: String,
}

/// One step of a [`FieldError`]'s path.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Segment {
    /// A key of a table or struct (`mavlink`), or several already joined (`methods.dqn`).
    Key(Cow<'static, str>),
    /// An element of a list (`[3]`).
    Index(usize),
}

impl FieldError {
    /// `key`'s value has `problem`.
    pub fn new(key: impl Into<Cow<'static, str>>, problem: impl Into<String>) -> Self {
        FieldError { path: vec![Segment::Key(key.into())], problem: problem.into() }
    }

    /// The value checked itself has `problem`; the callers say where it is.
    pub fn here(problem: impl Into<String>) -> Self {
        FieldError { path: Vec::new(), problem: problem.into() }
    }

    /// The same problem, seen from the table or struct that holds the value under `key`.
    pub fn within(mut self, key: impl Into<Cow<'static, str>>) -> Self {
        self.path.insert(0, Segment::Key(key.into()));
        self
    }

    /// The same problem, seen from the list that holds the value at `index`.
    pub fn at_index(mut self, index: usize) -> Self {
        self.path.insert(0, Segment::Index(index));
        self
    }

    /// The path as users read it: `points[3].lat`; empty for the whole input.
    pub fn path(&self) -> String {
        let mut shown = String::new();
        for segment in &self.path {
            match segment {
                Segment::Key(key) if shown.is_empty() => shown.push_str(key),
                Segment::Key(key) => {
                    shown.push('.');
                    shown.push_str(key);
                }
                Segment::Index(i) => shown.push_str(&format!("[{i}]")),
            }
        }
        shown
    }

    /// What is wrong, without the path.
    pub fn problem(&self) -> &str {
        &self.problem
    }
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() { f.write_str(&self.problem) } else { write!(f, "{}: {}", self.path(), self.problem) }
    }
}

impl std::error::Error for FieldError {}

/// A section of a file (or a whole file) with values serde cannot check: ranges, ids, lists that
/// must not be empty. `Err` names the first bad value, its path relative to the section.
pub trait Validate {
    /// What the check needs from outside the section: `()` for most; the cruise speed the go-slow
    /// speeds must stay below, the number of points a scenario gives probabilities for.
    type Context;

    /// Checks every value against `context`.
    fn validate_in(&self, context: Self::Context) -> Result<(), FieldError>;

    /// Checks every value of a section that needs no context.
    fn validate(&self) -> Result<(), FieldError>
    where
        Self: Validate<Context = ()>,
    {
        self.validate_in(())
    }
}

/// Shows a number as a person would write it: `1e308`, not 309 digits.
pub fn number(x: f64) -> String {
    if x != 0.0 && x.is_finite() && !(1e-4..1e7).contains(&x.abs()) { format!("{x:e}") } else { format!("{x}") }
}

/// The range checks of every numeric key; `Err` names the key alone, and callers extend the path.
pub mod range {
    use super::{FieldError, number};

    /// `key`'s value `x` must be a finite number in `min..=max` (`unit` follows the numbers, e.g. `" s"`).
    pub fn float(key: &'static str, x: f64, min: f64, max: f64, unit: &str) -> Result<(), FieldError> {
        if x.is_finite() && (min..=max).contains(&x) {
            Ok(())
        } else {
            Err(FieldError::new(
                key,
                format!("{}{unit} is out of range {}..={}{unit}", number(x), number(min), number(max)),
            ))
        }
    }

    /// [`float`] for an `f32` key (the RL agents' rates and coefficients).
    pub fn float32(key: &'static str, x: f32, min: f64, max: f64, unit: &str) -> Result<(), FieldError> {
        // Through its shortest decimal form, so that `1e30` is shown as written, not widened.
        let widened = x.to_string().parse::<f64>().unwrap_or(f64::NAN);
        float(key, widened, min, max, unit)
    }

    /// `key`'s whole-number value `n` must be in `min..=max`.
    pub fn whole(key: &'static str, n: u64, min: u64, max: u64, unit: &str) -> Result<(), FieldError> {
        if (min..=max).contains(&n) {
            Ok(())
        } else {
            Err(FieldError::new(key, format!("{n}{unit} is out of range {min}..={max}{unit}")))
        }
    }

    /// [`whole`] for a `usize` key.
    pub fn count(key: &'static str, n: usize, min: u64, max: u64, unit: &str) -> Result<(), FieldError> {
        whole(key, n as u64, min, max, unit)
    }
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

/// " (did you mean \"perceptron\"?)" when one of `candidates` is a likely typo of `word`: the
/// closest by edit distance, ignoring case, within a third of its length (at least 1); else "".
pub fn did_you_mean<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> String {
    let lower = word.to_lowercase();
    let best = candidates
        .into_iter()
        .map(|c| (edit_distance(&lower, &c.to_lowercase()), c))
        .filter(|&(d, c)| d <= (c.chars().count() / 3).max(1))
        .min_by_key(|&(d, _)| d);
    best.map_or_else(String::new, |(_, c)| format!(" (did you mean {c:?}?)"))
}

/// Levenshtein distance in characters.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let replaced = diagonal + usize::from(ca != cb);
            diagonal = row[j + 1];
            row[j + 1] = replaced.min(row[j] + 1).min(row[j + 1] + 1);
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_typo_is_answered_with_the_closest_name_and_nonsense_with_nothing() {
        let names = ["perceptron", "ppo", "ppo-fresh", "A-fast", "A-slow"];
        assert_eq!(did_you_mean("perceptorn", names), " (did you mean \"perceptron\"?)");
        assert_eq!(did_you_mean("a-fsat", names), " (did you mean \"A-fast\"?)");
        assert_eq!(did_you_mean("ppo-frsh", names), " (did you mean \"ppo-fresh\"?)");
        assert_eq!(did_you_mean("oracle", names), "");
        assert_eq!(did_you_mean("pp", ["ppo", "dqn"]), " (did you mean \"ppo\"?)", "one edit is always close");
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("", "abc"), 3);
    }

    #[test]
    fn ranges_are_inclusive_and_refuse_what_is_not_a_number() {
        use range::{count, float, float32, whole};
        let refused = |key: &'static str, problem: &str| Err(FieldError::new(key, problem));
        assert_eq!(float("t", 5.0, 0.1, 5.0, " s"), Ok(()));
        assert_eq!(float("t", 0.1, 0.1, 5.0, " s"), Ok(()));
        assert_eq!(float("t", 1e308, 0.1, 86400.0, " s"), refused("t", "1e308 s is out of range 0.1..=86400 s"));
        assert_eq!(float("a", 1e-300, 0.1, 20.0, ""), refused("a", "1e-300 is out of range 0.1..=20"));
        assert!(float("t", f64::NAN, 0.0, 1.0, "").is_err());
        assert!(float("t", f64::INFINITY, 0.0, f64::MAX, "").is_err());
        assert_eq!(whole("n", 0, 1, 10, ""), refused("n", "0 is out of range 1..=10"));
        assert_eq!(count("n", 10, 1, 10, " missions"), Ok(()));
        assert_eq!(float32("lr", 1e30, 1e-9, 1.0, ""), refused("lr", "1e30 is out of range 1e-9..=1"));
    }

    #[test]
    fn a_field_error_path_grows_outwards_and_shows_as_users_read_it() {
        let e = FieldError::new("connect_timeout_s", "1e308 s is out of range 1..=86400 s").within("mavlink");
        assert_eq!(e.path(), "mavlink.connect_timeout_s");
        assert_eq!(e.problem(), "1e308 s is out of range 1..=86400 s");
        assert_eq!(e.to_string(), "mavlink.connect_timeout_s: 1e308 s is out of range 1..=86400 s");

        let e = FieldError::new("lat", "91 is not a latitude").at_index(3).within("points");
        assert_eq!(e.to_string(), "points[3].lat: 91 is not a latitude");
        let e = FieldError::here("0.5 is not a probability").at_index(2).at_index(7).within("missions");
        assert_eq!(e.to_string(), "missions[7][2]: 0.5 is not a probability");
        assert_eq!(FieldError::new("a", "x").at_index(0).to_string(), "[0].a: x");
        // A key may already be a joined path: the text is the same as one segment at a time.
        assert_eq!(FieldError::new("k", "x").within("methods.dqn").to_string(), "methods.dqn.k: x");
        assert_eq!(
            FieldError::new("k", "x").within("methods.dqn").path(),
            FieldError::new("k", "x").within("dqn").within("methods").path()
        );
    }

    #[test]
    fn a_field_error_without_a_path_is_its_problem_alone() {
        let e = FieldError::here("a plan needs at least one point of interest");
        assert_eq!(e.path(), "");
        assert_eq!(e.to_string(), "a plan needs at least one point of interest");
        assert_eq!(e.clone().within("points").to_string(), "points: a plan needs at least one point of interest");
        assert_ne!(e.clone().within("a").within("b"), e.within("b").within("a"));
    }

    #[test]
    fn the_trait_passes_its_context_and_needs_none_for_most() {
        struct Speeds(Vec<f64>);
        impl Validate for Speeds {
            type Context = f64;
            fn validate_in(&self, cruise: f64) -> Result<(), FieldError> {
                match self.0.iter().position(|&v| v >= cruise) {
                    Some(i) => Err(FieldError::here(format!("{} m/s is not below {cruise}", self.0[i])).at_index(i)),
                    None => Ok(()),
                }
            }
        }
        struct Missions(u64);
        impl Validate for Missions {
            type Context = ();
            fn validate_in(&self, (): ()) -> Result<(), FieldError> {
                range::whole("missions", self.0, 0, 10, "")
            }
        }
        assert_eq!(Speeds(vec![1.0, 5.0]).validate_in(4.0).unwrap_err().to_string(), "[1]: 5 m/s is not below 4");
        assert!(Speeds(vec![1.0, 5.0]).validate_in(6.0).is_ok());
        assert_eq!(
            Missions(11).validate().unwrap_err().within("agent").to_string(),
            "agent.missions: 11 is out of range 0..=10"
        );
        assert!(Missions(10).validate().is_ok());
    }

    #[test]
    fn range_checks_name_the_key_and_the_range() {
        let e = range::float("t", 1e308, 0.1, 86400.0, " s").unwrap_err();
        assert_eq!(e.within("mavlink").to_string(), "mavlink.t: 1e308 s is out of range 0.1..=86400 s");
        assert_eq!(range::whole("n", 0, 1, 10, "").unwrap_err().to_string(), "n: 0 is out of range 1..=10");
        assert_eq!(range::float("t", 5.0, 0.1, 5.0, " s"), Ok(()));
        assert!(range::float("t", f64::NAN, 0.1, 5.0, " s").is_err());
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
