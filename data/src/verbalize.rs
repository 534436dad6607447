//! Waypoint verbalization: 20 waypoints in words, the guide the teacher's reflective reasoning gets
//! ("go straight 12 m, speeding up, then curve gently left; stop within 30 m").
//!
//! The trajectory is cut in two phases (0-2.5 s and 2.5-5 s). Each phase is named by its heading
//! change (straight, gently, plain or sharp turn), its length, and its speed trend; the second phase is
//! said only where it differs from the first. A trajectory whose final speed is near zero ends with
//! where it stops.

const DT: f64 = 0.25;
const STOP_SPEED: f64 = 0.3;

fn heading(a: [f64; 2], b: [f64; 2]) -> Option<f64> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    (dx.hypot(dy) > 0.05).then(|| dy.atan2(dx))
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI
}

/// Words for a heading change (radians, left positive) over a phase.
fn turn_words(dpsi: f64) -> &'static str {
    let deg = dpsi.to_degrees();
    match deg.abs() {
        d if d < 3.0 => "go straight",
        d if d < 15.0 => {
            if deg > 0.0 {
                "curve gently left"
            } else {
                "curve gently right"
            }
        }
        d if d < 45.0 => {
            if deg > 0.0 {
                "curve left"
            } else {
                "curve right"
            }
        }
        _ => {
            if deg > 0.0 {
                "turn left"
            } else {
                "turn right"
            }
        }
    }
}

fn trend_words(v_from: f64, v_to: f64) -> &'static str {
    let dv = v_to - v_from;
    if dv > 0.75 {
        "speeding up"
    } else if dv < -0.75 {
        "slowing down"
    } else {
        "at steady speed"
    }
}

/// Describe `waypoints` (t = 0.25 .. 5 s, ego frame) of a car moving at `init_speed` m/s at t = 0.
pub fn verbalize(waypoints: &[[f64; 2]; 20], init_speed: f64) -> String {
    let mut pts = vec![[0.0, 0.0]];
    pts.extend_from_slice(waypoints);
    let seg = |i: usize| (pts[i + 1][0] - pts[i][0]).hypot(pts[i + 1][1] - pts[i][1]);
    let speed_at = |i: usize| seg(i) / DT; // mean speed over step i
    let final_speed = speed_at(19);
    // Heading at the start is the ego's (+x); later headings from the path, carried over stops.
    let mut psi = [0.0f64; 21];
    for i in 1..=20 {
        psi[i] = heading(pts[i - 1], pts[i]).unwrap_or(psi[i - 1]);
    }
    // (turn words, length, speed trend) of steps from..to.
    let phase = |from: usize, to: usize, v_from: f64| -> (&'static str, f64, &'static str) {
        let dist: f64 = (from..to).map(seg).sum();
        let dpsi = wrap(psi[to] - psi[from]); // psi[0] = 0: the ego starts along +x
        (turn_words(dpsi), dist, trend_words(v_from, speed_at(to - 1)))
    };
    let total: f64 = (0..20).map(seg).sum();
    if total < 0.5 {
        return if init_speed < STOP_SPEED { "stay stopped".into() } else { "stop now".into() };
    }
    let (turn1, d1, trend1) = phase(0, 10, init_speed);
    let (turn2, d2, trend2) = phase(10, 20, speed_at(9));
    let mut text = if (turn1, trend1) == (turn2, trend2) || (final_speed < STOP_SPEED && d2 < 1.0) {
        // One phase: said once, over the whole length.
        let (turn, _, trend) = phase(0, 20, init_speed);
        format!("{turn} {total:.0} m, {trend}")
    } else {
        format!("{turn1} {d1:.0} m, {trend1}, then {turn2} {d2:.0} m, {trend2}")
    };
    if final_speed < STOP_SPEED {
        // Where the car comes to rest: the first step from which it no longer moves.
        let rest = (0..20).rev().take_while(|&i| speed_at(i) < STOP_SPEED).last().unwrap_or(19);
        let dist: f64 = (0..rest).map(seg).sum();
        text.push_str(&format!("; stop within {:.0} m", dist.ceil()));
    }
    text
}

/// The 20 waypoints as text, for a model that writes its trajectory as tokens (the paper's
/// text-based waypoints ablation): "x,y" in metres with one decimal, space-separated.
pub fn waypoints_text(waypoints: &[[f64; 2]; 20]) -> String {
    waypoints.iter().map(|p| format!("{:.1},{:.1}", p[0], p[1])).collect::<Vec<_>>().join(" ")
}

/// The waypoints [`waypoints_text`] wrote, read back from generated text (trimmed); None unless it
/// holds exactly 20 finite "x,y" pairs.
pub fn parse_waypoints_text(text: &str) -> Option<[[f64; 2]; 20]> {
    let pairs: Vec<[f64; 2]> = text
        .split_whitespace()
        .map(|pair| {
            let (x, y) = pair.split_once(',')?;
            let (x, y) = (x.parse::<f64>().ok()?, y.parse::<f64>().ok()?);
            (x.is_finite() && y.is_finite()).then_some([x, y])
        })
        .collect::<Option<_>>()?;
    pairs.try_into().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waypoints_text_reads_back_to_a_decimal() {
        let w: [[f64; 2]; 20] = std::array::from_fn(|k| [2.04 * (k + 1) as f64, -0.013 * (k * k) as f64]);
        let text = waypoints_text(&w);
        assert!(text.starts_with("2.0,-0.0 4.1,-0.0 6.1,-0.1"), "{text}");
        let back = parse_waypoints_text(&format!(" {text}\n")).unwrap();
        for k in 0..20 {
            assert!((back[k][0] - w[k][0]).abs() <= 0.05 + 1e-9 && (back[k][1] - w[k][1]).abs() <= 0.05 + 1e-9, "{k}");
        }
        // 19 pairs, a word, a pair without its comma, a NaN: not a trajectory.
        let short: Vec<&str> = text.split(' ').take(19).collect();
        assert!(parse_waypoints_text(&short.join(" ")).is_none());
        assert!(parse_waypoints_text(&format!("{text} stop")).is_none());
        assert!(parse_waypoints_text(&text.replacen(',', ";", 1)).is_none());
        assert!(parse_waypoints_text(&text.replacen("2.0", "NaN", 1)).is_none());
    }

    fn path(speeds: impl Fn(usize) -> f64, curvature: f64) -> [[f64; 2]; 20] {
        let (mut s, mut out) = (0.0, [[0.0; 2]; 20]);
        for (i, p) in out.iter_mut().enumerate() {
            s += speeds(i) * DT;
            let h = curvature * s;
            *p = if curvature == 0.0 { [s, 0.0] } else { [h.sin() / curvature, (1.0 - h.cos()) / curvature] };
        }
        out
    }

    #[test]
    fn straight_at_steady_speed() {
        assert_eq!(verbalize(&path(|_| 10.0, 0.0), 10.0), "go straight 50 m, at steady speed");
    }

    #[test]
    fn speeding_up_then_curving_left() {
        // 2 m/s faster each phase, then a gentle left arc in the second half only.
        let mut w = path(|i| 4.0 + 0.2 * i as f64, 0.0);
        let base = w[9];
        for p in &mut w[10..20] {
            let s = p[0] - base[0];
            let k = 0.02;
            *p = [base[0] + (k * s).sin() / k, base[1] + (1.0 - (k * s).cos()) / k];
        }
        let t = verbalize(&w, 4.0);
        assert_eq!(t, "go straight 12 m, speeding up, then curve left 17 m, speeding up", "{t}");
    }

    #[test]
    fn slowing_to_a_stop() {
        let t = verbalize(&path(|i| (8.0 - 0.6 * i as f64).max(0.0), 0.0), 8.0);
        assert!(t.starts_with("go straight") && t.contains("slowing down") && t.ends_with("; stop within 15 m"), "{t}");
    }

    #[test]
    fn right_turn_and_standing_still() {
        let t = verbalize(&path(|_| 5.0, -0.08), 5.0);
        assert_eq!(t, "turn right 25 m, at steady speed");
        let t = verbalize(&path(|_| 8.0, -0.005), 8.0);
        assert_eq!(t, "curve gently right 40 m, at steady speed");
        assert_eq!(verbalize(&[[0.0, 0.0]; 20], 0.0), "stay stopped");
    }
}
