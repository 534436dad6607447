//! The server's fault mode (`ogd serve --faults 429=0.2,500=0.1,slow=0.1,malformed=0.1`): the given
//! share of chat requests is answered with a 429, a 500, a reply held back for `slow_ms`, or a 200
//! whose body is not a completion; the rest are served. Which request gets which is a pure function of
//! `seed` and the request's arrival number, so a test run can be repeated. For testing clients (`ogd
//! reflect`'s retries), never for production.

use crate::{Result, ServeError};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    TooMany,
    Internal,
    Slow,
    Malformed,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Faults {
    /// Cumulative shares, in the order 429, 500, slow, malformed.
    shares: [f64; 4],
    pub slow_ms: u64,
    pub seed: u64,
}

impl Faults {
    pub fn parse(spec: &str) -> Result<Faults> {
        let bad = |message: String| ServeError::FaultSpec { spec: spec.into(), message };
        let mut f = Faults { shares: [0.0; 4], slow_ms: 5000, seed: 0 };
        let mut share = [0.0; 4];
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (k, v) = item.split_once('=').ok_or_else(|| bad(format!("{item:?} is not key=value")))?;
            let num = |v: &str| v.parse::<f64>().map_err(|_| bad(format!("{k}: {v:?} is not a number")));
            match k {
                "429" => share[0] = num(v)?,
                "500" => share[1] = num(v)?,
                "slow" => share[2] = num(v)?,
                "malformed" => share[3] = num(v)?,
                "slow_ms" => f.slow_ms = v.parse().map_err(|_| bad(format!("slow_ms: {v:?} is not a whole number of milliseconds")))?,
                "seed" => f.seed = v.parse().map_err(|_| bad(format!("seed: {v:?} is not a whole number")))?,
                _ => return Err(bad(format!("unknown key {k:?} (known: 429, 500, slow, malformed, slow_ms, seed)"))),
            }
        }
        if share.iter().any(|s| !(0.0..=1.0).contains(s)) || share.iter().sum::<f64>() > 1.0 + 1e-9 {
            return Err(bad("each share is in [0, 1] and together they are at most 1".into()));
        }
        let mut acc = 0.0;
        for (c, s) in f.shares.iter_mut().zip(share) {
            acc += s;
            *c = acc;
        }
        Ok(f)
    }

    /// The fault for the `n`-th request, if any.
    pub fn pick(&self, n: u64) -> Option<Fault> {
        let u = (splitmix(self.seed ^ splitmix(n)) >> 11) as f64 / (1u64 << 53) as f64;
        let which = self.shares.iter().position(|&c| u < c)?;
        Some([Fault::TooMany, Fault::Internal, Fault::Slow, Fault::Malformed][which])
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_are_kept_and_bad_specs_named() {
        let f = Faults::parse("429=0.2, 500=0.1,slow=0.1,malformed=0.1,slow_ms=10,seed=3").unwrap();
        let n = 20_000;
        let count = |want: Fault| (0..n).filter(|&i| f.pick(i) == Some(want)).count() as f64 / n as f64;
        for (fault, share) in [(Fault::TooMany, 0.2), (Fault::Internal, 0.1), (Fault::Slow, 0.1), (Fault::Malformed, 0.1)] {
            assert!((count(fault) - share).abs() < 0.015, "{fault:?}: {}", count(fault));
        }
        assert_eq!(f.slow_ms, 10);
        assert_eq!(f.pick(7), Faults::parse("429=0.2,500=0.1,slow=0.1,malformed=0.1,seed=3").unwrap().pick(7));
        for bad in ["429", "429=x", "teapot=0.1", "429=0.8,500=0.5"] {
            assert!(Faults::parse(bad).is_err(), "{bad}");
        }
        assert!(Faults::parse("").unwrap().pick(1).is_none());
    }
}
