//! The servers of the experiments: a running `taco-server` given by URL, or one started here
//! on a model file ([`start_server`], the one place `taco-sim` starts servers).

use std::collections::BTreeMap;
use std::path::Path;

use taco_gain_loop::grpc::{check_target, normalize_url};
use taco_server_process::ServerProcess;

use crate::error::EvalError;
use crate::methods::Method;

/// Starts a `taco-server` (`$TACO_SERVER_BIN` or the one next to this executable, see
/// [`ServerProcess::default_bin`]) on `model`, on a free loopback port, and says so on stderr
/// (`TITLE: URL (MODEL, pid N)`). The server is killed when the returned process is dropped.
pub fn start_server(title: &str, model: &Path) -> Result<ServerProcess, EvalError> {
    let err = |source| EvalError::Server {
        model: model.to_path_buf(),
        source,
    };
    let bin = ServerProcess::default_bin().map_err(err)?;
    let p = ServerProcess::start(&bin, model, &[]).map_err(err)?;
    eprintln!(
        "{title}: {} ({}, pid {})",
        p.url(),
        model.display(),
        p.pid()
    );
    Ok(p)
}

/// The server an experiment talks to.
#[derive(Debug)]
pub struct Served {
    /// Its URL (`http://…`).
    pub url: String,
    /// The process started for it (`None`: a given server); killed on drop.
    pub process: Option<ServerProcess>,
}

/// `given` if any (refused unless loopback or `allow_remote`), else a server started on
/// `model` ([`start_server`]).
pub fn serve(
    given: Option<&str>,
    allow_remote: bool,
    title: &str,
    model: &Path,
) -> Result<Served, EvalError> {
    if let Some(u) = given {
        check_target(u, allow_remote).map_err(EvalError::Target)?;
        return Ok(Served {
            url: normalize_url(u),
            process: None,
        });
    }
    let p = start_server(title, model)?;
    Ok(Served {
        url: p.url(),
        process: Some(p),
    })
}

/// The servers of a Table II run.
#[derive(Debug, Default)]
pub struct MethodServers {
    /// Each server-backed method's URL (for [`crate::eval::run_table2`]).
    pub urls: BTreeMap<Method, String>,
    /// The servers started for the run; killed on drop.
    pub processes: Vec<ServerProcess>,
}

/// The model file of the multi-airframe Full model (what `serve_methods` starts for the Full
/// method when the vehicles are of another airframe).
pub const FULL_AIRFRAME_MODEL: &str = "full_airframe.json";

/// For each server-backed method of `methods` ([`Method::tuners`], in table order): its URL in
/// `given`, else a server started on its model file in `models_dir` (with `other_airframe`, the
/// Full method's is [`FULL_AIRFRAME_MODEL`]).
pub fn serve_methods(
    methods: &[Method],
    given: &BTreeMap<Method, String>,
    allow_remote: bool,
    models_dir: &Path,
    other_airframe: bool,
) -> Result<MethodServers, EvalError> {
    let mut out = MethodServers::default();
    for (m, model_file, _) in Method::tuners() {
        if !methods.contains(&m) {
            continue;
        }
        let model_file = if other_airframe && model_file == "full.json" {
            FULL_AIRFRAME_MODEL
        } else {
            model_file
        };
        let s = serve(
            given.get(&m).map(String::as_str),
            allow_remote,
            m.title(),
            &models_dir.join(model_file),
        )?;
        out.urls.insert(m, s.url);
        out.processes.extend(s.process);
    }
    Ok(out)
}

/// The Full-model server of `eval adapt` and `eval speeds`: `given` if any, else one started
/// on the `full` method's model file in `models_dir`.
pub fn serve_full(
    given: Option<&str>,
    allow_remote: bool,
    models_dir: &Path,
) -> Result<Served, EvalError> {
    let full = Method::parse("full")?;
    let model = full.model_file().ok_or(EvalError::NoServer(full.name()))?;
    serve(given, allow_remote, full.title(), &models_dir.join(model))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_given_server_is_checked_and_normalised() {
        let s = serve(Some("127.0.0.1:50051"), false, "x", Path::new("none.json")).unwrap();
        assert_eq!(s.url, "http://127.0.0.1:50051");
        assert!(s.process.is_none());
        let e = serve(Some("10.1.2.3:50051"), false, "x", Path::new("none.json")).unwrap_err();
        assert!(e.to_string().contains("--allow-remote"), "{e}");
    }

    #[test]
    fn only_the_server_methods_of_a_run_get_servers() {
        let m = |n| Method::parse(n).unwrap();
        let given = BTreeMap::from([
            (m("full"), "127.0.0.1:1".to_string()),
            (m("notraj"), "127.0.0.1:2".to_string()),
        ]);
        let s = serve_methods(
            &[m("mpc"), m("notraj")],
            &given,
            false,
            Path::new("x"),
            false,
        )
        .unwrap();
        assert_eq!(
            s.urls.into_iter().collect::<Vec<_>>(),
            [(m("notraj"), "http://127.0.0.1:2".to_string())]
        );
        assert!(s.processes.is_empty());
        let none = serve_methods(
            &[m("nominal")],
            &BTreeMap::new(),
            false,
            Path::new("x"),
            false,
        )
        .unwrap();
        assert!(none.urls.is_empty());
        // Another airframe: the Full method's server runs the multi-airframe model.
        let e = serve_methods(&[m("full")], &BTreeMap::new(), false, Path::new("x"), true)
            .unwrap_err()
            .to_string();
        assert!(e.contains(FULL_AIRFRAME_MODEL), "{e}");
        // `full-airframe` runs on the multi-airframe model on the Crazyflie too, beside `full`
        // on the single-airframe one.
        for (method, file) in [
            ("full", "full.json"),
            ("full-airframe", FULL_AIRFRAME_MODEL),
        ] {
            let e = serve_methods(&[m(method)], &BTreeMap::new(), false, Path::new("x"), false)
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("x/{file}")), "{method}: {e}");
        }
        let full = serve_full(Some("localhost:3"), false, Path::new("x")).unwrap();
        assert!(full.url.ends_with("localhost:3"), "{}", full.url);
    }
}
