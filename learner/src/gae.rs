//! Generalised advantage estimation (Schulman et al. 2016, Eq. 11–16) on time-major data.

/// Advantages for `n` environments × H steps, time-major (index `t * n + i`).
///
/// `next_values[t * n + i]` is the value to bootstrap step t from: 0 after a terminal step,
/// V(final observation) after a truncation, V(o_{t+1}) otherwise (V(o_H) at the last step).
/// `boundary` marks steps that ended an episode (terminal or truncated): the recursion does
/// not carry across them.
///
/// δ_t = r_t + γ·V_next,t − V(o_t);  A_t = δ_t + γλ·A_{t+1} (A_{t+1} = 0 across a boundary).
pub fn gae(
    n: usize,
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    boundary: &[bool],
    gamma: f32,
    lambda: f32,
) -> Vec<f32> {
    let len = rewards.len();
    assert!(
        n > 0 && len.is_multiple_of(n),
        "gae: length {len} is not a multiple of {n} environments"
    );
    assert!(
        values.len() == len && next_values.len() == len && boundary.len() == len,
        "gae: lengths differ"
    );
    let h = len / n;
    let mut adv = vec![0.0f32; len];
    for i in 0..n {
        let mut carry = 0.0f32;
        for t in (0..h).rev() {
            let k = t * n + i;
            let delta = rewards[k] + gamma * next_values[k] - values[k];
            if boundary[k] {
                carry = 0.0;
            }
            carry = delta + gamma * lambda * carry;
            adv[k] = carry;
        }
    }
    adv
}

/// 1 − Var(returns − values) / Var(returns): 1 is a perfect critic, ≤ 0 no better than a
/// constant; NaN when the returns have no variance.
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let var = |xs: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = xs.collect();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64
    };
    let var_y = var(&mut returns.iter().map(|&x| x as f64));
    if var_y == 0.0 {
        return f64::NAN;
    }
    1.0 - var(&mut returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64)) / var_y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_with_terminals_and_truncations_mixed() {
        // One env, 4 steps: step 1 terminal, step 2 truncated (bootstrap 5.0), step 3 plain.
        let r = [1.0, 2.0, 3.0, 4.0];
        let v = [0.5, 1.0, 1.5, 2.0];
        let next = [1.0, 0.0, 5.0, 6.0]; // V(o1), terminal → 0, V(final) = 5, V(o4) = 6
        let boundary = [false, true, true, false];
        let (g, l) = (0.9f32, 0.8f32);
        let a = gae(1, &r, &v, &next, &boundary, g, l);
        let d3 = 4.0 + g * 6.0 - 2.0;
        let d2 = 3.0 + g * 5.0 - 1.5; // truncation: no carry from step 3
        let d1 = 2.0 + g * 0.0 - 1.0; // terminal: no carry from step 2
        let d0 = 1.0 + g * 1.0 - 0.5;
        let want = [d0 + g * l * d1, d1, d2, d3];
        for (x, w) in a.iter().zip(want) {
            assert!((x - w).abs() < 1e-5, "{a:?} vs {want:?}");
        }
    }

    #[test]
    fn gae_columns_are_independent_environments() {
        // Two envs interleaved time-major must equal each env alone.
        let r = [1.0, -1.0, 0.5, 0.25, 2.0, 0.0];
        let v = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
        let nv = [0.3, 0.4, 0.5, 0.6, 0.9, 1.0];
        let b = [false, false, true, false, false, false];
        let both = gae(2, &r, &v, &nv, &b, 0.99, 0.95);
        for i in 0..2 {
            let col = |x: &[f32]| x.iter().skip(i).step_by(2).copied().collect::<Vec<_>>();
            let cb: Vec<bool> = b.iter().skip(i).step_by(2).copied().collect();
            let alone = gae(1, &col(&r), &col(&v), &col(&nv), &cb, 0.99, 0.95);
            assert_eq!(col(&both), alone);
        }
    }

    #[test]
    fn lambda_one_and_zero_are_monte_carlo_and_td() {
        let r = [1.0, 1.0, 1.0];
        let v = [0.0; 3];
        let nv = [0.0; 3];
        let b = [false, false, true];
        let mc = gae(1, &r, &v, &nv, &b, 0.5, 1.0);
        assert_eq!(mc, vec![1.75, 1.5, 1.0]);
        let td = gae(1, &r, &v, &nv, &b, 0.5, 0.0);
        assert_eq!(td, vec![1.0, 1.0, 1.0]);
    }

    #[test]
    fn explained_variance_bounds() {
        let y = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(explained_variance(&y, &y), 1.0);
        assert_eq!(explained_variance(&[2.5; 4], &y), 0.0);
        assert!(explained_variance(&[0.0; 2], &[1.0, 1.0]).is_nan());
    }
}
