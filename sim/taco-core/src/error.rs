//! The one error type of a value that fails validation: which field (its path in the request,
//! the file or the configuration) and why. Every crate's validation returns it, so a server can
//! map it to INVALID_ARGUMENT naming the field, and a command line can print it as is.

/// A field that is invalid or outside a limit; `field` is its path (`vehicles[2].gains.kp_x`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {msg}")]
pub struct FieldError {
    pub field: String,
    pub msg: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, msg: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            msg: msg.into(),
        }
    }

    /// The same error under `prefix` (`state` + `vel` → `state.vel`; an empty field becomes
    /// `prefix`; an index field `[3]` is appended without a dot).
    pub fn under(self, prefix: &str) -> Self {
        let field = if self.field.is_empty() {
            prefix.to_string()
        } else if prefix.is_empty() {
            self.field
        } else if self.field.starts_with('[') {
            format!("{prefix}{}", self.field)
        } else {
            format!("{prefix}.{}", self.field)
        };
        Self { field, ..self }
    }
}

/// `Err(FieldError)` unless `v` is finite.
pub fn finite(field: impl Into<String>, v: f64) -> Result<f64, FieldError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(FieldError::new(field, format!("must be finite, got {v}")))
    }
}

/// `X,Y,Z` (three finite numbers, spaces allowed) as a vector; the error names `field`.
pub fn parse_xyz(field: &str, s: &str) -> Result<[f64; 3], FieldError> {
    let v = s
        .split(',')
        .map(|c| {
            c.trim()
                .parse::<f64>()
                .map_err(|_| FieldError::new(field, format!("`{}` is not a number", c.trim())))
        })
        .collect::<Result<Vec<_>, _>>()?;
    match v[..] {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([x, y, z]),
        _ => Err(FieldError::new(
            field,
            format!("expected X,Y,Z (3 finite numbers), got `{s}`"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xyz_vectors() {
        assert_eq!(
            parse_xyz("offset_m", " 1, -2.5,0 ").unwrap(),
            [1.0, -2.5, 0.0]
        );
        for (bad, why) in [
            ("1,2", "expected X,Y,Z"),
            ("1,2,3,4", "expected X,Y,Z"),
            ("1,x,3", "`x` is not a number"),
            ("1,inf,3", "expected X,Y,Z"),
        ] {
            let e = parse_xyz("offset_m", bad).unwrap_err();
            assert_eq!(e.field, "offset_m");
            assert!(e.msg.contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn prefixes_join_paths() {
        let e = FieldError::new("vel", "bad");
        assert_eq!(e.clone().under("state").field, "state.vel");
        assert_eq!(e.clone().under("").field, "vel");
        assert_eq!(FieldError::new("", "bad").under("state").field, "state");
        assert_eq!(FieldError::new("[3]", "bad").under("kp").field, "kp[3]");
        assert_eq!(e.to_string(), "vel: bad");
        assert!(finite("x", f64::NAN).is_err());
        assert_eq!(finite("x", 1.5), Ok(1.5));
    }
}
