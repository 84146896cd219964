//! The gain methods of Table II, in one table: [`METHODS`]. Everything else — the
//! `--methods` parser and its default list, the `--server-NAME` flags, which servers are
//! started, the row titles, the order of the rows and of the runs — is derived from it, so a
//! method is added by one entry here (a new model: a [`Flies::Tuner`] entry; a new way of
//! flying: a [`Flies`] variant and its arm in [`crate::eval`]'s `fly_set`).

use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

use serde::{Serialize, Serializer};

use crate::error::UnknownName;

/// How a method picks the gains of a flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flies {
    /// [`taco_core::Gains::NOMINAL`], no server.
    Nominal,
    /// One gain set per trajectory by CMA-ES on full rollouts (`EvalConfig::oracle_static`).
    OracleStatic,
    /// Gains re-optimised every replan on true rollouts (`EvalConfig::oracle_adaptive`).
    OracleAdaptive,
    /// The lockstep gain loop against a `taco-server` with this model.
    Tuner {
        /// The model file under the models folder (`--models-dir`).
        model_file: &'static str,
        /// The command line's flag giving a running server instead (`server-full`).
        server_flag: &'static str,
    },
    /// The nonlinear MPC of taco-mpc (its paper settings).
    Mpc,
}

/// One row of Table II.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodSpec {
    /// Command-line (and JSON/CSV) name.
    pub name: &'static str,
    /// Row title (the paper's).
    pub title: &'static str,
    pub flies: Flies,
    /// Whether the default `--methods` list runs it (opt-in methods are named explicitly).
    pub by_default: bool,
}

/// Every method, in the order of the default `--methods` list (and of the rows when all run).
pub const METHODS: &[MethodSpec] = &[
    MethodSpec {
        name: "nominal",
        title: "Nominal",
        flies: Flies::Nominal,
        by_default: true,
    },
    MethodSpec {
        name: "oracle-static",
        title: "Oracle (Static)",
        flies: Flies::OracleStatic,
        by_default: true,
    },
    MethodSpec {
        name: "oracle-adaptive",
        title: "Oracle (Adaptive)",
        flies: Flies::OracleAdaptive,
        by_default: true,
    },
    MethodSpec {
        name: "full",
        title: "TACO (Full)",
        flies: Flies::Tuner {
            model_file: "full.json",
            server_flag: "server-full",
        },
        by_default: true,
    },
    // Issue 16's first check (the multi-airframe model within 10 % of the single-airframe one
    // on the Crazyflie) in one run: `--airframe crazyflie --methods nominal,full,full-airframe`.
    // On any other airframe `full` already runs on this model.
    MethodSpec {
        name: "full-airframe",
        title: "TACO (Full, multi-airframe)",
        flies: Flies::Tuner {
            model_file: "full_airframe.json",
            server_flag: "server-full-airframe",
        },
        by_default: false,
    },
    MethodSpec {
        name: "notraj",
        title: "TACO (No-Traj)",
        flies: Flies::Tuner {
            model_file: "notraj.json",
            server_flag: "server-notraj",
        },
        by_default: true,
    },
    MethodSpec {
        name: "mpc",
        title: "MPC",
        flies: Flies::Mpc,
        by_default: true,
    },
];

/// One of Table II's gain methods: an entry of [`METHODS`] (ordered as the table; serialised
/// as its name).
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Method(usize);

impl Method {
    /// Every method, in table order.
    pub fn all() -> impl ExactSizeIterator<Item = Method> {
        (0..METHODS.len()).map(Method)
    }

    /// The methods that fly against a server (model file and server flag).
    pub fn tuners() -> impl Iterator<Item = (Method, &'static str, &'static str)> {
        Self::all().filter_map(|m| match m.spec().flies {
            Flies::Tuner {
                model_file,
                server_flag,
            } => Some((m, model_file, server_flag)),
            _ => None,
        })
    }

    /// The default `--methods`: every name run by default ([`MethodSpec::by_default`]), in
    /// table order, comma-separated.
    pub fn default_list() -> &'static str {
        static LIST: OnceLock<String> = OnceLock::new();
        LIST.get_or_init(|| {
            Self::all()
                .filter(|m| m.spec().by_default)
                .map(Method::name)
                .collect::<Vec<_>>()
                .join(",")
        })
    }

    fn names() -> Vec<&'static str> {
        Self::all().map(Method::name).collect()
    }

    pub fn spec(self) -> &'static MethodSpec {
        &METHODS[self.0]
    }

    pub fn name(self) -> &'static str {
        self.spec().name
    }

    /// Row title (the paper's).
    pub fn title(self) -> &'static str {
        self.spec().title
    }

    pub fn flies(self) -> Flies {
        self.spec().flies
    }

    /// The model file (under the models folder) of a server-backed method.
    pub fn model_file(self) -> Option<&'static str> {
        match self.flies() {
            Flies::Tuner { model_file, .. } => Some(model_file),
            _ => None,
        }
    }

    /// The method named `s` (surrounding whitespace ignored).
    pub fn parse(s: &str) -> Result<Self, UnknownName> {
        Self::all()
            .find(|m| m.name() == s.trim())
            .ok_or_else(|| UnknownName {
                what: "method",
                name: s.to_string(),
                expected: Self::names().join(", "),
            })
    }
}

impl FromStr for Method {
    type Err = UnknownName;

    fn from_str(s: &str) -> Result<Self, UnknownName> {
        Self::parse(s)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl fmt::Debug for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl Serialize for Method {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use super::*;

    #[test]
    fn names_titles_and_server_flags_are_unique() {
        let names: BTreeSet<_> = METHODS.iter().map(|m| m.name).collect();
        assert_eq!(names.len(), METHODS.len());
        let titles: BTreeSet<_> = METHODS.iter().map(|m| m.title).collect();
        assert_eq!(titles.len(), METHODS.len());
        let flags: Vec<_> = Method::tuners().map(|(_, _, f)| f).collect();
        assert_eq!(flags.iter().collect::<BTreeSet<_>>().len(), flags.len());
        for (m, model, flag) in Method::tuners() {
            assert!(flag.starts_with("server-"), "{m}: {flag}");
            assert!(model.ends_with(".json"), "{m}: {model}");
        }
        for m in METHODS {
            assert!(!m.name.is_empty() && !m.name.contains([',', ' ']));
        }
    }

    #[test]
    fn parse_round_trips_and_rejects_unknown_names() {
        for m in Method::all() {
            assert_eq!(Method::parse(m.name()).unwrap(), m);
            assert_eq!(format!(" {m} ").parse::<Method>().unwrap(), m);
            assert_eq!(serde_json::to_value(m).unwrap(), m.name());
        }
        let e = Method::parse("bayes").unwrap_err();
        assert_eq!(e.name, "bayes");
        assert!(e.to_string().contains("unknown method `bayes`"), "{e}");
        assert!(e.to_string().contains("oracle-static"), "{e}");
    }

    #[test]
    fn default_list_is_every_default_method_in_table_order() {
        let parsed: Vec<Method> = Method::default_list()
            .split(',')
            .map(|s| s.parse().unwrap())
            .collect();
        assert_eq!(
            parsed,
            Method::all()
                .filter(|m| m.spec().by_default)
                .collect::<Vec<_>>()
        );
        assert_eq!(
            Method::default_list(),
            "nominal,oracle-static,oracle-adaptive,full,notraj,mpc"
        );
        // The opt-in method parses, and sorts between its neighbours of the table.
        let fa = Method::parse("full-airframe").unwrap();
        assert!(Method::parse("full").unwrap() < fa && fa < Method::parse("notraj").unwrap());
        // Ordering (a BTreeMap key) is the table's.
        let mut sorted = parsed.clone();
        sorted.sort();
        assert_eq!(sorted, parsed);
    }

    #[test]
    fn only_tuner_methods_have_model_files() {
        let with: Vec<&str> = Method::all()
            .filter(|m| m.model_file().is_some())
            .map(Method::name)
            .collect();
        assert_eq!(with, ["full", "full-airframe", "notraj"]);
        assert_eq!(
            Method::parse("full").unwrap().model_file(),
            Some("full.json")
        );
    }
}
