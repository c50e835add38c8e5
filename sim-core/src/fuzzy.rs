//! A general Mamdani fuzzy inference system (SPEC §8): linguistic variables on bounded
//! universes with triangle, trapezoid and Gaussian sets, a rule table, min/product AND and
//! implication, max aggregation and centroid defuzzification, loaded from TOML.
//!
//! The centroid is integrated numerically with the trapezoid rule on `resolution` evenly
//! spaced points of the output universe (default 10 001, so a set's centroid is exact to
//! ≈ 1e-7 of the universe's width). The engine is not on the simulator's hot path: the fuzzy
//! reward tabulates its eight discrete corners once with this very computation.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use thiserror::Error;

/// Why a fuzzy spec or an evaluation was refused.
#[derive(Debug, Error, PartialEq)]
pub enum FuzzyError {
    /// The TOML did not parse or has an unknown or mistyped key.
    #[error("fuzzy spec: {0}")]
    Toml(String),
    /// The spec parsed but does not describe a usable system.
    #[error("fuzzy spec: {0}")]
    Invalid(String),
    /// An evaluation got the wrong number of inputs or a non-finite one.
    #[error("fuzzy input: {0}")]
    BadInput(String),
    /// No rule fired for these inputs, so the output is undefined.
    #[error("fuzzy inference: no rule fires for inputs {0:?}")]
    NoRuleFired(Vec<f64>),
}

/// The shape of a membership function and its parameters, in the variable's units.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ShapeKind {
    /// `params = [a, b, c]`: 0 outside (a, c), 1 at b, linear between; a = b or b = c makes a
    /// shoulder whose edge point belongs to the set with degree 1.
    Triangle,
    /// `params = [a, b, c, d]`: rises on (a, b), 1 on [b, c], falls on (c, d).
    Trapezoid,
    /// `params = [mean, sigma]`: exp(−(x − mean)² / (2σ²)).
    Gaussian,
}

/// One fuzzy set as written in the spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetSpec {
    /// Linguistic term, unique within its variable.
    pub name: String,
    /// Membership function shape.
    pub shape: ShapeKind,
    /// Shape parameters (see [`ShapeKind`]).
    pub params: Vec<f64>,
}

/// One linguistic variable as written in the spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariableSpec {
    /// Variable name, unique among the inputs.
    pub name: String,
    /// [min, max]; inputs are clamped into it, the output is integrated over it.
    pub universe: [f64; 2],
    /// Its fuzzy sets.
    pub sets: Vec<SetSpec>,
}

/// One rule: `if` maps input names to set names (an input left out is "don't care"),
/// `then` names an output set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuleSpec {
    /// Antecedent: input name → set name, combined with the AND operator.
    #[serde(rename = "if")]
    pub antecedent: BTreeMap<String, String>,
    /// Consequent: an output set name.
    #[serde(rename = "then")]
    pub consequent: String,
}

/// T-norm used for AND and for implication.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TNorm {
    /// min(a, b); as implication, clips the consequent.
    #[default]
    Min,
    /// a · b; as implication, scales the consequent.
    Product,
}

impl TNorm {
    #[inline]
    fn apply(self, a: f64, b: f64) -> f64 {
        match self {
            TNorm::Min => a.min(b),
            TNorm::Product => a * b,
        }
    }
}

/// Operators and integration settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EngineOptions {
    /// AND over a rule's antecedent: `min` (SPEC §8) or `product`.
    pub and: TNorm,
    /// Implication: `min` (clip, SPEC §8) or `product`.
    pub implication: TNorm,
    /// Aggregation of the implied sets; only `max` (SPEC §8).
    pub aggregation: String,
    /// Defuzzification; only `centroid` (SPEC §8).
    pub defuzzification: String,
    /// Integration points over the output universe (≥ 3).
    pub resolution: usize,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            and: TNorm::Min,
            implication: TNorm::Min,
            aggregation: "max".into(),
            defuzzification: "centroid".into(),
            resolution: 10_001,
        }
    }
}

/// A whole Mamdani system as written in TOML.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FuzzySpec {
    /// Operators and integration settings.
    #[serde(default)]
    pub engine: EngineOptions,
    /// Input variables, in the order [`MamdaniEngine::evaluate`] takes them.
    pub input: Vec<VariableSpec>,
    /// The output variable.
    pub output: VariableSpec,
    /// The rule table.
    pub rule: Vec<RuleSpec>,
}

/// A validated membership function.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Membership {
    /// Trapezoid (a, b, c, d); a triangle is (a, b, b, c).
    Trapezoid([f64; 4]),
    /// Gaussian (mean, σ > 0).
    Gaussian {
        /// Centre.
        mean: f64,
        /// Spread, > 0.
        sigma: f64,
    },
}

impl Membership {
    /// Degree of membership of `x`, in [0, 1].
    #[inline]
    pub fn degree(&self, x: f64) -> f64 {
        match *self {
            Membership::Trapezoid([a, b, c, d]) => {
                if (b..=c).contains(&x) {
                    1.0
                } else if x <= a || x >= d {
                    0.0
                } else if x < b {
                    (x - a) / (b - a)
                } else {
                    (d - x) / (d - c)
                }
            }
            Membership::Gaussian { mean, sigma } => {
                (-(x - mean).powi(2) / (2.0 * sigma * sigma)).exp()
            }
        }
    }
}

#[derive(Clone, Debug)]
struct Variable {
    name: String,
    universe: [f64; 2],
    set_names: Vec<String>,
    sets: Vec<Membership>,
}

#[derive(Clone, Debug)]
struct Rule {
    /// Per input: the set index, or None for "don't care".
    antecedent: Vec<Option<usize>>,
    consequent: usize,
}

/// A validated Mamdani system, ready to evaluate.
#[derive(Clone, Debug)]
pub struct MamdaniEngine {
    inputs: Vec<Variable>,
    output: Variable,
    rules: Vec<Rule>,
    options: EngineOptions,
}

fn invalid(msg: impl Into<String>) -> FuzzyError {
    FuzzyError::Invalid(msg.into())
}

fn build_variable(spec: &VariableSpec, role: &str) -> Result<Variable, FuzzyError> {
    let [lo, hi] = spec.universe;
    if !(lo.is_finite() && hi.is_finite() && lo < hi) {
        return Err(invalid(format!(
            "{role} `{}`: empty universe [{lo}, {hi}] (need min < max)",
            spec.name
        )));
    }
    if spec.sets.is_empty() {
        return Err(invalid(format!("{role} `{}` has no sets", spec.name)));
    }
    let mut set_names = Vec::new();
    let mut sets = Vec::new();
    for s in &spec.sets {
        let ctx = || format!("{role} `{}`, set `{}`", spec.name, s.name);
        if set_names.contains(&s.name) {
            return Err(invalid(format!("{}: defined twice", ctx())));
        }
        if s.params.iter().any(|p| !p.is_finite()) {
            return Err(invalid(format!("{}: parameters must be finite", ctx())));
        }
        let want = match s.shape {
            ShapeKind::Triangle => 3,
            ShapeKind::Trapezoid => 4,
            ShapeKind::Gaussian => 2,
        };
        if s.params.len() != want {
            return Err(invalid(format!(
                "{}: {:?} needs {want} parameters, got {}",
                ctx(),
                s.shape,
                s.params.len()
            )));
        }
        let p = &s.params;
        let m = match s.shape {
            ShapeKind::Triangle => Membership::Trapezoid([p[0], p[1], p[1], p[2]]),
            ShapeKind::Trapezoid => Membership::Trapezoid([p[0], p[1], p[2], p[3]]),
            ShapeKind::Gaussian => {
                if p[1] <= 0.0 {
                    return Err(invalid(format!("{}: sigma must be > 0", ctx())));
                }
                Membership::Gaussian {
                    mean: p[0],
                    sigma: p[1],
                }
            }
        };
        if let Membership::Trapezoid(q) = m
            && !q.windows(2).all(|w| w[0] <= w[1])
        {
            return Err(invalid(format!(
                "{}: parameters must be non-decreasing, got {:?}",
                ctx(),
                s.params
            )));
        }
        set_names.push(s.name.clone());
        sets.push(m);
    }
    Ok(Variable {
        name: spec.name.clone(),
        universe: spec.universe,
        set_names,
        sets,
    })
}

impl MamdaniEngine {
    /// Parses and validates a TOML spec.
    pub fn from_toml(text: &str) -> Result<Self, FuzzyError> {
        let spec: FuzzySpec = toml::from_str(text).map_err(|e| FuzzyError::Toml(e.to_string()))?;
        Self::new(&spec)
    }

    /// Validates a spec: universes non-empty, sets well-formed, rules naming only existing
    /// inputs and sets, and every input and every input set used by some rule.
    pub fn new(spec: &FuzzySpec) -> Result<Self, FuzzyError> {
        let o = &spec.engine;
        if o.aggregation != "max" {
            return Err(invalid(format!(
                "engine.aggregation `{}` is not supported (use `max`)",
                o.aggregation
            )));
        }
        if o.defuzzification != "centroid" {
            return Err(invalid(format!(
                "engine.defuzzification `{}` is not supported (use `centroid`)",
                o.defuzzification
            )));
        }
        if o.resolution < 3 {
            return Err(invalid("engine.resolution must be at least 3"));
        }
        if spec.input.is_empty() {
            return Err(invalid("no inputs"));
        }
        let inputs = spec
            .input
            .iter()
            .map(|v| build_variable(v, "input"))
            .collect::<Result<Vec<_>, _>>()?;
        for (i, v) in inputs.iter().enumerate() {
            if inputs[..i].iter().any(|w| w.name == v.name) {
                return Err(invalid(format!("input `{}` defined twice", v.name)));
            }
        }
        let output = build_variable(&spec.output, "output")?;
        if spec.rule.is_empty() {
            return Err(invalid("no rules"));
        }
        let mut used = inputs
            .iter()
            .map(|v| vec![false; v.sets.len()])
            .collect::<Vec<_>>();
        let mut rules = Vec::new();
        for (r, rs) in spec.rule.iter().enumerate() {
            let mut antecedent = vec![None; inputs.len()];
            for (var, set) in &rs.antecedent {
                let vi = inputs
                    .iter()
                    .position(|v| &v.name == var)
                    .ok_or_else(|| invalid(format!("rule {}: unknown input `{var}`", r + 1)))?;
                let si = inputs[vi]
                    .set_names
                    .iter()
                    .position(|s| s == set)
                    .ok_or_else(|| {
                        invalid(format!(
                            "rule {}: input `{var}` has no set `{set}` (it has {:?})",
                            r + 1,
                            inputs[vi].set_names
                        ))
                    })?;
                antecedent[vi] = Some(si);
                used[vi][si] = true;
            }
            if antecedent.iter().all(Option::is_none) {
                return Err(invalid(format!("rule {}: empty antecedent", r + 1)));
            }
            let consequent = output
                .set_names
                .iter()
                .position(|s| s == &rs.consequent)
                .ok_or_else(|| {
                    invalid(format!(
                        "rule {}: output `{}` has no set `{}` (it has {:?})",
                        r + 1,
                        output.name,
                        rs.consequent,
                        output.set_names
                    ))
                })?;
            rules.push(Rule {
                antecedent,
                consequent,
            });
        }
        for (v, u) in inputs.iter().zip(&used) {
            if !u.iter().any(|&b| b) {
                return Err(invalid(format!(
                    "input `{}` is not covered by any rule",
                    v.name
                )));
            }
            if let Some(si) = u.iter().position(|&b| !b) {
                return Err(invalid(format!(
                    "input `{}`, set `{}` is not covered by any rule",
                    v.name, v.set_names[si]
                )));
            }
        }
        Ok(Self {
            inputs,
            output,
            rules,
            options: spec.engine.clone(),
        })
    }

    /// Input variable names, in evaluation order.
    pub fn input_names(&self) -> impl Iterator<Item = &str> {
        self.inputs.iter().map(|v| v.name.as_str())
    }

    /// The output universe [min, max].
    pub fn output_universe(&self) -> [f64; 2] {
        self.output.universe
    }

    /// Each rule's firing strength for `inputs` (clamped into their universes).
    pub fn firing_strengths(&self, inputs: &[f64]) -> Result<Vec<f64>, FuzzyError> {
        if inputs.len() != self.inputs.len() {
            return Err(FuzzyError::BadInput(format!(
                "expected {} inputs, got {}",
                self.inputs.len(),
                inputs.len()
            )));
        }
        if let Some(i) = inputs.iter().position(|x| !x.is_finite()) {
            return Err(FuzzyError::BadInput(format!(
                "input `{}` is not finite",
                self.inputs[i].name
            )));
        }
        Ok(self
            .rules
            .iter()
            .map(|rule| {
                rule.antecedent
                    .iter()
                    .enumerate()
                    .filter_map(|(vi, s)| s.map(|s| (vi, s)))
                    .fold(f64::NAN, |acc, (vi, si)| {
                        let v = &self.inputs[vi];
                        let x = inputs[vi].clamp(v.universe[0], v.universe[1]);
                        let mu = v.sets[si].degree(x);
                        if acc.is_nan() {
                            mu
                        } else {
                            self.options.and.apply(acc, mu)
                        }
                    })
            })
            .collect())
    }

    /// The crisp output for `inputs`: fuzzify, fire the rules, imply, aggregate with max and
    /// take the centroid over the output universe.
    pub fn evaluate(&self, inputs: &[f64]) -> Result<f64, FuzzyError> {
        let strengths = self.firing_strengths(inputs)?;
        if strengths.iter().all(|&w| w <= 0.0) {
            return Err(FuzzyError::NoRuleFired(inputs.to_vec()));
        }
        let [lo, hi] = self.output.universe;
        let n = self.options.resolution;
        let h = (hi - lo) / (n - 1) as f64;
        let (mut area, mut moment) = (0.0, 0.0);
        for i in 0..n {
            let y = lo + i as f64 * h;
            let mu = self
                .rules
                .iter()
                .zip(&strengths)
                .fold(0.0f64, |acc, (rule, &w)| {
                    acc.max(
                        self.options
                            .implication
                            .apply(w, self.output.sets[rule.consequent].degree(y)),
                    )
                });
            let weight = if i == 0 || i == n - 1 { 0.5 } else { 1.0 };
            area += weight * mu;
            moment += weight * mu * y;
        }
        if area <= 0.0 {
            return Err(FuzzyError::NoRuleFired(inputs.to_vec()));
        }
        Ok(moment / area)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_input_spec(output_sets: &str, rules: &str) -> String {
        format!(
            r#"
[[input]]
name = "x"
universe = [0.0, 1.0]
sets = [{{ name = "Lo", shape = "trapezoid", params = [0.0, 0.0, 0.2, 0.8] }},
        {{ name = "Hi", shape = "trapezoid", params = [0.2, 0.8, 1.0, 1.0] }}]
[output]
name = "y"
universe = [-1.0, 1.0]
sets = [{output_sets}]
{rules}
"#
        )
    }

    #[test]
    fn triangle_centroid_is_the_mean_of_its_vertices() {
        let spec = one_input_spec(
            r#"{ name = "A", shape = "triangle", params = [-1.0, -1.0, -0.5] },
               { name = "B", shape = "triangle", params = [-0.6, 0.1, 0.9] }"#,
            "[[rule]]\nif = { x = \"Lo\" }\nthen = \"A\"\n[[rule]]\nif = { x = \"Hi\" }\nthen = \"B\"\n",
        );
        let e = MamdaniEngine::from_toml(&spec).unwrap();
        // x = 0 fires only Lo with degree 1: the output is triangle A unclipped.
        assert!((e.evaluate(&[0.0]).unwrap() - (-2.5 / 3.0)).abs() < 1e-6);
        assert!((e.evaluate(&[1.0]).unwrap() - (-0.6 + 0.1 + 0.9) / 3.0).abs() < 1e-6);
    }

    #[test]
    fn clipped_trapezoid_centroid_matches_hand_computation() {
        // Output set: trapezoid (0, 0.5, 0.5, 1) = triangle; clipped at h = 0.5 it becomes the
        // trapezoid (0, 0.25, 0.75, 1) of height 0.5, symmetric → centroid 0.5.
        // A second set (−1, −1, 0, 0) clipped at 0.5 → rectangle-ish on [−1, −0.5] rising…
        let spec = one_input_spec(
            r#"{ name = "P", shape = "triangle", params = [0.0, 0.5, 1.0] },
               { name = "N", shape = "trapezoid", params = [-1.0, -1.0, -0.5, 0.0] }"#,
            "[[rule]]\nif = { x = \"Lo\" }\nthen = \"N\"\n[[rule]]\nif = { x = \"Hi\" }\nthen = \"P\"\n",
        );
        let e = MamdaniEngine::from_toml(&spec).unwrap();
        // x = 0.5: Lo = Hi = 0.5. Aggregate = clip(N, 0.5) ∪ clip(P, 0.5), disjoint supports.
        // clip(N,0.5): 0.5 on [−1, −0.25], then falls to 0 at 0 → area 0.375 + 0.0625 = 0.4375,
        //   moment = 0.5·(−0.25² − 1)/2 + ∫_{−0.25}^{0} (−2y)·y dy = −0.265625 − 0.0104167.
        // clip(P,0.5): trapezoid (0, .25, .75, 1) height 0.5: area 0.375, centroid 0.5.
        let area_n = 0.4375;
        let moment_n = 0.5 * (0.0625 - 1.0) / 2.0 - 2.0 * (0.25f64.powi(3)) / 3.0;
        let expected = (moment_n + 0.375 * 0.5) / (area_n + 0.375);
        assert!(
            (e.evaluate(&[0.5]).unwrap() - expected).abs() < 1e-6,
            "{} vs {expected}",
            e.evaluate(&[0.5]).unwrap()
        );
    }

    #[test]
    fn gaussian_centroid_is_its_mean_when_the_universe_is_symmetric_about_it() {
        let spec = one_input_spec(
            r#"{ name = "G", shape = "gaussian", params = [0.25, 0.1] },
               { name = "H", shape = "gaussian", params = [-0.5, 0.05] }"#,
            "[[rule]]\nif = { x = \"Lo\" }\nthen = \"G\"\n[[rule]]\nif = { x = \"Hi\" }\nthen = \"H\"\n",
        );
        let e = MamdaniEngine::from_toml(&spec).unwrap();
        // Tails beyond the universe are negligible (> 7σ on the near side).
        assert!((e.evaluate(&[0.0]).unwrap() - 0.25).abs() < 1e-6);
        // Clipped at 1 − (0.9−0.8)… x = 0.9: Lo = 0, Hi = 1 → H alone → its mean.
        assert!((e.evaluate(&[0.9]).unwrap() + 0.5).abs() < 1e-6);
    }

    #[test]
    fn product_implication_scales_instead_of_clipping() {
        let mut spec: FuzzySpec = toml::from_str(&one_input_spec(
            r#"{ name = "A", shape = "triangle", params = [-1.0, -1.0, 0.0] },
               { name = "B", shape = "triangle", params = [0.0, 1.0, 1.0] }"#,
            "[[rule]]\nif = { x = \"Lo\" }\nthen = \"A\"\n[[rule]]\nif = { x = \"Hi\" }\nthen = \"B\"\n",
        ))
        .unwrap();
        spec.engine.implication = TNorm::Product;
        let e = MamdaniEngine::new(&spec).unwrap();
        // x = 0.35: Lo = 0.75, Hi = 0.25; scaled triangles keep their centroids ∓2/3 and areas
        // 0.5·w each → (0.375·(−2/3) + 0.125·(2/3)) / 0.5 = −1/3.
        assert!((e.evaluate(&[0.35]).unwrap() + 1.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn invalid_specs_are_rejected_with_a_clear_message() {
        let good_sets = r#"{ name = "A", shape = "triangle", params = [-1.0, -1.0, 0.0] }"#;
        let r_lo_hi = "[[rule]]\nif = { x = \"Lo\" }\nthen = \"A\"\n[[rule]]\nif = { x = \"Hi\" }\nthen = \"A\"\n";
        let cases = [
            (
                one_input_spec(
                    good_sets,
                    "[[rule]]\nif = { x = \"Middle\" }\nthen = \"A\"\n",
                ),
                "has no set `Middle`",
            ),
            (
                one_input_spec(good_sets, "[[rule]]\nif = { x = \"Lo\" }\nthen = \"Z\"\n"),
                "has no set `Z`",
            ),
            (
                one_input_spec(good_sets, "[[rule]]\nif = { q = \"Lo\" }\nthen = \"A\"\n"),
                "unknown input `q`",
            ),
            (
                one_input_spec(good_sets, "[[rule]]\nif = { x = \"Lo\" }\nthen = \"A\"\n"),
                "set `Hi` is not covered",
            ),
            (
                one_input_spec(r#"{ name = "A", shape = "circle", params = [] }"#, r_lo_hi),
                "unknown variant `circle`",
            ),
            (
                one_input_spec(
                    r#"{ name = "A", shape = "triangle", params = [0.0, 1.0] }"#,
                    r_lo_hi,
                ),
                "needs 3 parameters",
            ),
            (
                one_input_spec(
                    r#"{ name = "A", shape = "triangle", params = [1.0, 0.0, 2.0] }"#,
                    r_lo_hi,
                ),
                "non-decreasing",
            ),
            (
                one_input_spec(
                    r#"{ name = "A", shape = "gaussian", params = [0.0, 0.0] }"#,
                    r_lo_hi,
                ),
                "sigma",
            ),
            (
                one_input_spec(good_sets, r_lo_hi).replace("[-1.0, 1.0]", "[1.0, 1.0]"),
                "empty universe",
            ),
            (one_input_spec(good_sets, ""), "missing field `rule`"),
        ];
        for (text, needle) in cases {
            let err = MamdaniEngine::from_toml(&text).unwrap_err().to_string();
            assert!(err.contains(needle), "expected `{needle}` in `{err}`");
        }
        let two_inputs = one_input_spec(good_sets, r_lo_hi).replace(
            "[output]",
            "[[input]]\nname = \"z\"\nuniverse = [0.0, 1.0]\nsets = [{ name = \"S\", shape = \"triangle\", params = [0.0, 0.5, 1.0] }]\n[output]",
        );
        let err = MamdaniEngine::from_toml(&two_inputs)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("input `z` is not covered by any rule"),
            "{err}"
        );
    }

    #[test]
    fn evaluation_refuses_bad_inputs_and_silent_rule_tables() {
        let spec = one_input_spec(
            r#"{ name = "A", shape = "triangle", params = [-1.0, -1.0, 0.0] }"#,
            "[[rule]]\nif = { x = \"Lo\" }\nthen = \"A\"\n[[rule]]\nif = { x = \"Hi\" }\nthen = \"A\"\n",
        )
        .replace("[0.2, 0.8, 1.0, 1.0]", "[0.9, 0.95, 1.0, 1.0]")
        .replace("[0.0, 0.0, 0.2, 0.8]", "[0.0, 0.0, 0.1, 0.2]");
        let e = MamdaniEngine::from_toml(&spec).unwrap();
        assert!(matches!(
            e.evaluate(&[0.5]),
            Err(FuzzyError::NoRuleFired(_))
        ));
        assert!(matches!(
            e.evaluate(&[f64::NAN]),
            Err(FuzzyError::BadInput(_))
        ));
        assert!(matches!(
            e.evaluate(&[0.1, 0.2]),
            Err(FuzzyError::BadInput(_))
        ));
        // Inputs outside the universe are clamped into it.
        assert_eq!(e.evaluate(&[-5.0]).unwrap(), e.evaluate(&[0.0]).unwrap());
    }
}
