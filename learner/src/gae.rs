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

/// The value each of `n` environments' steps bootstraps from (time-major, index `t * n + i`),
/// as [`gae`] takes it: 0 after a terminal step (arrival or crash: nothing follows), V of the
/// final observation after a truncation (the 512-step timeout: the episode would have gone
/// on), V(o_{t+1}) otherwise, and V(o_H) of the observation after the last step.
///
/// `values` holds V(o_t) of every step, `last` V(o_H) per environment, and
/// `truncated_values` V(final observation) of each step listed in `truncation_index`.
pub fn next_values(
    n: usize,
    terminated: &[u8],
    truncation_index: &[u32],
    values: &[f32],
    last: &[f32],
    truncated_values: &[f32],
) -> Vec<f32> {
    let len = values.len();
    let mut next: Vec<f32> = (0..len)
        .map(|k| {
            if terminated[k] == 1 {
                0.0
            } else if k + n < len {
                values[k + n]
            } else {
                last[k % n]
            }
        })
        .collect();
    for (&k, &v) in truncation_index.iter().zip(truncated_values) {
        next[k as usize] = v;
    }
    next
}

/// Steps that ended an episode, terminal or truncated: the advantage recursion stops there.
pub fn boundaries(terminated: &[u8], truncated: &[u8]) -> Vec<bool> {
    terminated
        .iter()
        .zip(truncated)
        .map(|(a, b)| *a == 1 || *b == 1)
        .collect()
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

    /// Two environments × three steps. Env 0 crashes at t = 0 and times out at t = 2 (the
    /// last step); env 1 times out at t = 1 and runs on.
    #[test]
    fn terminal_steps_bootstrap_zero_and_truncated_ones_their_final_observation() {
        let n = 2;
        let values = [10.0, 11.0, 20.0, 21.0, 30.0, 31.0];
        let terminated = [1, 0, 0, 0, 0, 0];
        let truncation_index = [3, 4];
        let next = next_values(
            n,
            &terminated,
            &truncation_index,
            &values,
            &[40.0, 41.0],
            &[-1.0, -2.0],
        );
        assert_eq!(
            next,
            [
                0.0,  // env 0, t 0: crashed, nothing follows
                21.0, // env 1, t 0: V(o_1)
                30.0, // env 0, t 1: V(o_2) — the reset state after the crash is o_1
                -1.0, // env 1, t 1: truncated, V(final observation), not V(o_2) = 31
                -2.0, // env 0, t 2: truncated at the last step, not V(o_H) = 40
                41.0, // env 1, t 2: V(o_H)
            ]
        );
        assert_eq!(
            boundaries(&terminated, &[0, 0, 0, 1, 1, 0]),
            [true, false, false, true, true, false]
        );
    }

    #[test]
    fn a_truncated_episode_keeps_its_bootstrapped_value_in_the_advantage() {
        // One environment, one step that times out with reward 1: A = r + γ·V(final) − V.
        let next = next_values(1, &[0], &[0], &[2.0], &[100.0], &[4.0]);
        let adv = gae(1, &[1.0], &[2.0], &next, &[true], 0.5, 0.9);
        assert_eq!(adv, [1.0 + 0.5 * 4.0 - 2.0]);
        // The same step terminal instead: no bootstrap at all.
        let next = next_values(1, &[1], &[], &[2.0], &[100.0], &[]);
        assert_eq!(
            gae(1, &[1.0], &[2.0], &next, &[true], 0.5, 0.9),
            [1.0 - 2.0]
        );
    }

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
