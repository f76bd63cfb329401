//! Steered Euler integration of a flow-matching action chunk.
//!
//! Time convention of the runtime: noise at `tau = 1`, actions at `tau = 0`, `N` steps,
//! `tau_k = 1 - k/N` (computed fresh each step, so no drift accumulates) and `dtau = -1/N`.
//! One steered step is
//!
//! ```text
//! A += dtau * (v * (1 + s*gamma) + s*beta)
//! ```
//!
//! where `s = strength[b] * step_weight[k] * mask[b, h]` scales the adapter's modulation. With
//! `s == 1` this is exactly the paper's `v~ = v * (1 + gamma) + beta`; with `gamma = beta = 0`
//! it is exactly plain Euler (`v * 1 + 0 == v` in IEEE arithmetic). Arrays are flat,
//! row-major slices: `A` and `v` are (B, H, D); `gamma` and `beta` are (B, D) and broadcast over
//! the horizon (the paper's form) or (B, H, D) (per chunk position).
//!
//! Errors never leave the chunk half-updated by bad input: every input is checked for NaN and
//! infinity before the first write. Only an overflow of finite inputs can produce a non-finite
//! result; it is reported after the write.

use thiserror::Error;

/// Shape of a batch of action chunks: `batch` chunks of `horizon` actions of `dim` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkShape {
    pub batch: usize,
    pub horizon: usize,
    pub dim: usize,
}

impl ChunkShape {
    pub fn len(&self) -> usize {
        self.batch * self.horizon * self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Which array of a step held the bad value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Operand {
    Chunk,
    Velocity,
    Gamma,
    Beta,
    Mask,
    Strength,
    StepWeight,
}

impl Operand {
    pub fn name(self) -> &'static str {
        match self {
            Operand::Chunk => "chunk",
            Operand::Velocity => "velocity",
            Operand::Gamma => "gamma",
            Operand::Beta => "beta",
            Operand::Mask => "mask",
            Operand::Strength => "strength",
            Operand::StepWeight => "step_weights",
        }
    }
}

impl std::fmt::Display for Operand {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Clone, Debug, PartialEq, Error)]
pub enum IntegrateError {
    #[error("{operand} has {got} elements, expected {expected} for shape {shape:?}")]
    Length {
        operand: Operand,
        expected: usize,
        got: usize,
        shape: ChunkShape,
    },
    /// `step` is the flow step (0-based) when the loop driver reports it.
    #[error("non-finite value in {operand} at flat index {index}{}", step_suffix(*.step))]
    NonFinite {
        operand: Operand,
        index: usize,
        step: Option<usize>,
    },
    #[error("{what}: {detail}")]
    Invalid { what: &'static str, detail: String },
}

fn step_suffix(step: Option<usize>) -> String {
    step.map(|k| format!(" (flow step {k})"))
        .unwrap_or_default()
}

impl IntegrateError {
    /// Attach the flow step to a non-finite error raised inside the loop driver.
    pub fn at_step(self, k: usize) -> Self {
        match self {
            IntegrateError::NonFinite { operand, index, .. } => IntegrateError::NonFinite {
                operand,
                index,
                step: Some(k),
            },
            other => other,
        }
    }
}

/// A modulation tensor: broadcast over the horizon, or one value per chunk position.
#[derive(Clone, Copy, Debug)]
pub enum Modulation<'a> {
    /// (B, D): the paper's form, one value per action dimension.
    PerDim(&'a [f32]),
    /// (B, H, D): one value per chunk position and dimension.
    PerPosition(&'a [f32]),
}

impl<'a> Modulation<'a> {
    pub fn new(values: &'a [f32], per_position: bool) -> Self {
        if per_position {
            Modulation::PerPosition(values)
        } else {
            Modulation::PerDim(values)
        }
    }

    fn values(&self) -> &'a [f32] {
        match self {
            Modulation::PerDim(x) | Modulation::PerPosition(x) => x,
        }
    }

    fn expected_len(&self, shape: ChunkShape) -> usize {
        match self {
            Modulation::PerDim(_) => shape.batch * shape.dim,
            Modulation::PerPosition(_) => shape.len(),
        }
    }

    /// The `dim` values that apply to chunk `b`, position `h`.
    #[inline]
    fn row(&self, shape: ChunkShape, b: usize, h: usize) -> &'a [f32] {
        let d = shape.dim;
        match self {
            Modulation::PerDim(x) => &x[b * d..(b + 1) * d],
            Modulation::PerPosition(x) => {
                let start = (b * shape.horizon + h) * d;
                &x[start..start + d]
            }
        }
    }
}

/// The adapter's modulation for one step, and how strongly to apply it.
#[derive(Clone, Copy, Debug)]
pub struct Steering<'a> {
    pub gamma: Modulation<'a>,
    pub beta: Modulation<'a>,
    /// (B, H) in [0, 1]; 0 = no modulation at that position (frozen real-time-chunking prefix).
    pub mask: Option<&'a [f32]>,
    /// (B,): one strength per chunk, set by the runtime from the rollout's phase.
    pub strength: Option<&'a [f32]>,
    /// Multiplies every strength for this step (the per-flow-step weight).
    pub step_weight: f32,
}

impl Steering<'_> {
    /// The scale applied to the modulation at chunk `b`, position `h`.
    #[inline]
    fn scale(&self, horizon: usize, b: usize, h: usize) -> f32 {
        let strength = self.strength.map_or(1.0, |s| s[b]);
        let mask = self.mask.map_or(1.0, |m| m[b * horizon + h]);
        strength * self.step_weight * mask
    }

    fn validate(&self, shape: ChunkShape) -> Result<(), IntegrateError> {
        check_modulation(self.gamma, Operand::Gamma, shape)?;
        check_modulation(self.beta, Operand::Beta, shape)?;
        if let Some(mask) = self.mask {
            check_len(mask, shape.batch * shape.horizon, Operand::Mask, shape)?;
            check_finite(mask, Operand::Mask)?;
            if let Some(bad) = mask.iter().position(|m| !(0.0..=1.0).contains(m)) {
                return Err(IntegrateError::Invalid {
                    what: "mask",
                    detail: format!("values must lie in [0, 1]; index {bad} is {}", mask[bad]),
                });
            }
        }
        if let Some(strength) = self.strength {
            check_len(strength, shape.batch, Operand::Strength, shape)?;
            check_finite(strength, Operand::Strength)?;
        }
        if !self.step_weight.is_finite() {
            return Err(IntegrateError::NonFinite {
                operand: Operand::StepWeight,
                index: 0,
                step: None,
            });
        }
        Ok(())
    }
}

fn check_modulation(
    m: Modulation<'_>,
    op: Operand,
    shape: ChunkShape,
) -> Result<(), IntegrateError> {
    check_len(m.values(), m.expected_len(shape), op, shape)?;
    check_finite(m.values(), op)
}

fn check_len(
    x: &[f32],
    expected: usize,
    operand: Operand,
    shape: ChunkShape,
) -> Result<(), IntegrateError> {
    if x.len() == expected {
        Ok(())
    } else {
        Err(IntegrateError::Length {
            operand,
            expected,
            got: x.len(),
            shape,
        })
    }
}

/// First non-finite value, if any. NaN and infinity are exactly the bit patterns (sign
/// cleared) at or above the all-ones exponent, so the scan keeps an integer maximum: two vector
/// operations per eight values where the CPU has AVX2. The position is searched only when
/// something is wrong.
pub fn check_finite(x: &[f32], operand: Operand) -> Result<(), IntegrateError> {
    if simd::largest_magnitude(x) < EXPONENT_ALL_ONES {
        return Ok(());
    }
    Err(first_non_finite(x, operand))
}

#[inline(always)]
fn largest_magnitude(x: &[f32]) -> u32 {
    x.iter().fold(0u32, |acc, &v| max_magnitude(acc, v))
}

const EXPONENT_ALL_ONES: u32 = 0x7f80_0000;

/// The running maximum of `|v|`'s bit pattern; `>= EXPONENT_ALL_ONES` means non-finite.
#[inline(always)]
fn max_magnitude(acc: u32, v: f32) -> u32 {
    acc.max(v.to_bits() & 0x7fff_ffff)
}

fn first_non_finite(x: &[f32], operand: Operand) -> IntegrateError {
    IntegrateError::NonFinite {
        operand,
        index: x.iter().position(|v| !v.is_finite()).unwrap_or(0),
        step: None,
    }
}

/// One Euler step in place: `a += dtau * (v * (1 + s*gamma) + s*beta)`, or `a += dtau * v`
/// without steering.
///
/// The velocity and the modulation are checked before the first write. A non-finite chunk on
/// entry, or an overflow of finite inputs, shows as a non-finite chunk after the update: the
/// update itself tracks it, so the step makes two passes over the data, not four.
pub fn euler_step(
    a: &mut [f32],
    v: &[f32],
    steering: Option<&Steering<'_>>,
    dtau: f32,
    shape: ChunkShape,
) -> Result<(), IntegrateError> {
    check_len(a, shape.len(), Operand::Chunk, shape)?;
    check_len(v, shape.len(), Operand::Velocity, shape)?;
    check_finite(v, Operand::Velocity)?;
    if !dtau.is_finite() {
        return Err(IntegrateError::Invalid {
            what: "dtau",
            detail: format!("must be finite, got {dtau}"),
        });
    }
    if let Some(steer) = steering {
        steer.validate(shape)?;
    }
    if simd::update(a, v, steering, dtau, shape) < EXPONENT_ALL_ONES {
        Ok(())
    } else {
        Err(first_non_finite(a, Operand::Chunk))
    }
}

/// Values per tile of expanded modulation: enough that one flat kernel call amortizes its
/// set-up, small enough to live on the stack.
const TILE_VALUES: usize = 256;

/// The update after validation; returns the largest magnitude pattern written (see
/// [`check_finite`]). Everything below is `inline(always)` so that the AVX2 entry compiles it
/// all for AVX2.
#[inline(always)]
fn update(
    a: &mut [f32],
    v: &[f32],
    steering: Option<&Steering<'_>>,
    dtau: f32,
    shape: ChunkShape,
) -> u32 {
    let Some(steer) = steering else {
        return kernels::plain(a, v, dtau);
    };
    let d = shape.dim;
    if d == 0 || shape.horizon == 0 {
        return 0;
    }
    let broadcast = matches!(
        (steer.gamma, steer.beta),
        (Modulation::PerDim(_), Modulation::PerDim(_))
    );
    let tiled = broadcast && steer.mask.is_none() && d <= TILE_VALUES;
    let mut stack = [0.0f32; 2 * TILE_VALUES];
    let mut heap = Vec::new();
    let scratch: &mut [f32] = if 2 * d <= stack.len() {
        &mut stack
    } else {
        heap.resize(2 * d, 0.0);
        &mut heap
    };
    if tiled {
        steered_tiled(a, v, steer, dtau, shape, scratch)
    } else {
        let (one_plus_gamma, scaled_beta) = scratch[..2 * d].split_at_mut(d);
        steered_rows(a, v, steer, dtau, shape, one_plus_gamma, scaled_beta)
    }
}

/// The common case (the paper's form): one modulation row and one scale per chunk. The row is
/// expanded once into a tile of several rows, and the chunk is updated tile by tile with flat
/// loops, so short rows (D = 7) still run at full vector width.
#[inline(always)]
fn steered_tiled(
    a: &mut [f32],
    v: &[f32],
    steer: &Steering<'_>,
    dtau: f32,
    shape: ChunkShape,
    scratch: &mut [f32],
) -> u32 {
    let d = shape.dim;
    let hd = shape.horizon * d;
    let tile = (TILE_VALUES / d).clamp(1, shape.horizon) * d;
    let (one_plus_gamma, scaled_beta) = scratch[..2 * tile].split_at_mut(tile);
    let mut largest = 0u32;
    for b in 0..shape.batch {
        let s = steer.scale(shape.horizon, b, 0);
        let (gamma, beta) = (steer.gamma.row(shape, b, 0), steer.beta.row(shape, b, 0));
        expand_row(
            &mut one_plus_gamma[..d],
            &mut scaled_beta[..d],
            gamma,
            beta,
            s,
        );
        for start in (d..tile).step_by(d) {
            one_plus_gamma.copy_within(0..d, start);
            scaled_beta.copy_within(0..d, start);
        }
        let chunk = b * hd..(b + 1) * hd;
        let tiles = a[chunk.clone()].chunks_mut(tile).zip(v[chunk].chunks(tile));
        for (a_tile, v_tile) in tiles {
            let n = a_tile.len();
            let m = kernels::steered(
                a_tile,
                v_tile,
                &one_plus_gamma[..n],
                &scaled_beta[..n],
                dtau,
            );
            largest = largest.max(m);
        }
    }
    largest
}

/// `1 + s*gamma` and `s*beta` for one row. With `s == 1` these are `1 + gamma` and `beta`
/// exactly (`1 * x == x`), so a unit-strength step is the paper's expression bit for bit.
#[inline(always)]
fn expand_row(
    one_plus_gamma: &mut [f32],
    scaled_beta: &mut [f32],
    gamma: &[f32],
    beta: &[f32],
    s: f32,
) {
    let targets = one_plus_gamma.iter_mut().zip(scaled_beta.iter_mut());
    for ((g_out, b_out), (&g, &bt)) in targets.zip(gamma.iter().zip(beta)) {
        *g_out = 1.0 + s * g;
        *b_out = s * bt;
    }
}

/// Row by row, for masks and per-position modulation: a row's `1 + s*gamma` and `s*beta` are
/// expanded only when they differ from the previous row's.
#[inline(always)]
fn steered_rows(
    a: &mut [f32],
    v: &[f32],
    steer: &Steering<'_>,
    dtau: f32,
    shape: ChunkShape,
    one_plus_gamma: &mut [f32],
    scaled_beta: &mut [f32],
) -> u32 {
    let d = shape.dim;
    let per_position = matches!(steer.gamma, Modulation::PerPosition(_))
        || matches!(steer.beta, Modulation::PerPosition(_));
    let mut expanded_for: Option<(usize, f32)> = None;
    let mut largest = 0u32;
    let rows = a.chunks_exact_mut(d).zip(v.chunks_exact(d)).enumerate();
    for (row, (a_row, v_row)) in rows {
        let (b, h) = (row / shape.horizon, row % shape.horizon);
        let s = steer.scale(shape.horizon, b, h);
        if per_position || expanded_for != Some((b, s)) {
            expand_row(
                one_plus_gamma,
                scaled_beta,
                steer.gamma.row(shape, b, h),
                steer.beta.row(shape, b, h),
                s,
            );
            expanded_for = Some((b, s));
        }
        largest = largest.max(kernels::steered(
            a_row,
            v_row,
            one_plus_gamma,
            scaled_beta,
            dtau,
        ));
    }
    largest
}

/// The element-wise loops, written so they vectorize, each also returning the largest
/// magnitude pattern written, so the non-finite check costs no extra pass.
mod kernels {
    use super::max_magnitude;

    #[inline(always)]
    pub fn plain(a: &mut [f32], v: &[f32], dtau: f32) -> u32 {
        let mut largest = 0u32;
        for (ai, &vi) in a.iter_mut().zip(v) {
            *ai += dtau * vi;
            largest = max_magnitude(largest, *ai);
        }
        largest
    }

    #[inline(always)]
    pub fn steered(
        a: &mut [f32],
        v: &[f32],
        one_plus_gamma: &[f32],
        scaled_beta: &[f32],
        dtau: f32,
    ) -> u32 {
        let mut largest = 0u32;
        let modulation = one_plus_gamma.iter().zip(scaled_beta);
        for ((ai, &vi), (&gi, &bi)) in a.iter_mut().zip(v).zip(modulation) {
            *ai += dtau * (vi * gi + bi);
            largest = max_magnitude(largest, *ai);
        }
        largest
    }
}

/// Runtime CPU dispatch: the same code compiled for AVX2 where the CPU has it, baseline
/// otherwise. Both compute the same IEEE operations in the same order (Rust never contracts
/// into FMA), so results do not depend on the CPU.
mod simd {
    use super::{ChunkShape, Steering};

    pub fn update(
        a: &mut [f32],
        v: &[f32],
        steering: Option<&Steering<'_>>,
        dtau: f32,
        shape: ChunkShape,
    ) -> u32 {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { update_avx2(a, v, steering, dtau, shape) };
        }
        super::update(a, v, steering, dtau, shape)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn update_avx2(
        a: &mut [f32],
        v: &[f32],
        steering: Option<&Steering<'_>>,
        dtau: f32,
        shape: ChunkShape,
    ) -> u32 {
        super::update(a, v, steering, dtau, shape)
    }

    pub fn largest_magnitude(x: &[f32]) -> u32 {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above.
            return unsafe { largest_magnitude_avx2(x) };
        }
        super::largest_magnitude(x)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn largest_magnitude_avx2(x: &[f32]) -> u32 {
        super::largest_magnitude(x)
    }
}

/// What a velocity field returns at one flow step, owned (for Rust callers; the Python layer
/// borrows numpy arrays instead and calls [`euler_step`] itself).
pub struct FieldOutput {
    pub velocity: Vec<f32>,
    /// `(gamma, beta)`, each (B, D) or (B, H, D) as `per_position` says; `None` = unsteered.
    pub modulation: Option<(Vec<f32>, Vec<f32>)>,
    pub per_position: bool,
}

/// Options of the loop driver that stay fixed over the flow.
#[derive(Clone, Copy, Debug, Default)]
pub struct LoopOptions<'a> {
    pub mask: Option<&'a [f32]>,
    pub strength: Option<&'a [f32]>,
    /// (N,): one weight per flow step; all ones when absent.
    pub step_weights: Option<&'a [f32]>,
}

impl<'a> LoopOptions<'a> {
    /// Check the options once, before the first step.
    pub fn validate(&self, num_steps: usize, shape: ChunkShape) -> Result<(), IntegrateError> {
        if num_steps == 0 {
            return Err(IntegrateError::Invalid {
                what: "num_steps",
                detail: "must be at least 1".into(),
            });
        }
        if let Some(w) = self.step_weights {
            check_len(w, num_steps, Operand::StepWeight, shape)?;
            check_finite(w, Operand::StepWeight)?;
        }
        Ok(())
    }

    /// The steering of flow step `k` for the field's `gamma` and `beta`.
    pub fn steering(&self, k: usize, gamma: Modulation<'a>, beta: Modulation<'a>) -> Steering<'a> {
        Steering {
            gamma,
            beta,
            mask: self.mask,
            strength: self.strength,
            step_weight: self.step_weights.map_or(1.0, |w| w[k]),
        }
    }
}

/// `tau_k = 1 - k/N`, computed from integers each step so no rounding accumulates.
pub fn flow_time(k: usize, num_steps: usize) -> f64 {
    1.0 - k as f64 / num_steps as f64
}

/// `dtau = -1/N`: time runs from noise (1) to actions (0).
pub fn flow_dtau(num_steps: usize) -> f32 {
    -1.0 / num_steps as f32
}

/// Integrate `a` (noise on entry, actions on return) over `num_steps` steered Euler steps.
/// `field(k, tau_k, a)` returns the velocity and the modulation at each step.
pub fn integrate<F>(
    a: &mut [f32],
    shape: ChunkShape,
    num_steps: usize,
    options: LoopOptions<'_>,
    mut field: F,
) -> Result<(), IntegrateError>
where
    F: FnMut(usize, f64, &[f32]) -> FieldOutput,
{
    options.validate(num_steps, shape)?;
    let dtau = flow_dtau(num_steps);
    for k in 0..num_steps {
        let out = field(k, flow_time(k, num_steps), a);
        let steering = out.modulation.as_ref().map(|(gamma, beta)| {
            let wrap = |x| Modulation::new(x, out.per_position);
            options.steering(k, wrap(gamma), wrap(beta))
        });
        euler_step(a, &out.velocity, steering.as_ref(), dtau, shape).map_err(|e| e.at_step(k))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPE: ChunkShape = ChunkShape {
        batch: 2,
        horizon: 3,
        dim: 2,
    };

    fn ramp(n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|i| (i as f32 - 3.0) * scale).collect()
    }

    #[test]
    fn zero_modulation_is_plain_euler_exactly() {
        let v = ramp(SHAPE.len(), 0.37);
        let zeros = vec![0.0; SHAPE.batch * SHAPE.dim];
        let mut plain = ramp(SHAPE.len(), 0.11);
        let mut steered = plain.clone();
        euler_step(&mut plain, &v, None, -0.1, SHAPE).unwrap();
        let steer = Steering {
            gamma: Modulation::PerDim(&zeros),
            beta: Modulation::PerDim(&zeros),
            mask: None,
            strength: None,
            step_weight: 1.0,
        };
        euler_step(&mut steered, &v, Some(&steer), -0.1, SHAPE).unwrap();
        assert_eq!(plain, steered);
    }

    #[test]
    fn per_dim_broadcasts_over_horizon() {
        let v = vec![1.0; SHAPE.len()];
        let gamma = vec![1.0, 0.0, 0.5, 0.0]; // (B=2, D=2)
        let beta = vec![0.0, 2.0, 0.0, 0.0];
        let mut a = vec![0.0; SHAPE.len()];
        let steer = Steering {
            gamma: Modulation::PerDim(&gamma),
            beta: Modulation::PerDim(&beta),
            mask: None,
            strength: None,
            step_weight: 1.0,
        };
        euler_step(&mut a, &v, Some(&steer), 1.0, SHAPE).unwrap();
        // b = 0: (2, 3) at every h; b = 1: (1.5, 1)
        assert_eq!(
            a,
            vec![2.0, 3.0, 2.0, 3.0, 2.0, 3.0, 1.5, 1.0, 1.5, 1.0, 1.5, 1.0]
        );
    }

    #[test]
    fn mask_zero_leaves_positions_unmodulated() {
        let v = vec![1.0; SHAPE.len()];
        let gamma = vec![1.0; SHAPE.batch * SHAPE.dim];
        let mask = vec![0.0, 1.0, 0.5, 1.0, 1.0, 0.0]; // (B, H)
        let mut a = vec![0.0; SHAPE.len()];
        let steer = Steering {
            gamma: Modulation::PerDim(&gamma),
            beta: Modulation::PerDim(&gamma),
            mask: Some(&mask),
            strength: Some(&[1.0, 2.0]),
            step_weight: 0.5,
        };
        euler_step(&mut a, &v, Some(&steer), 1.0, SHAPE).unwrap();
        let per_row: Vec<f32> = a.chunks(2).map(|r| r[0]).collect();
        // s = strength * 0.5 * mask; value = 1 + 2s
        assert_eq!(per_row, vec![1.0, 2.0, 1.5, 3.0, 3.0, 1.0]);
    }

    #[test]
    fn nan_velocity_is_reported_before_any_write() {
        let mut v = vec![1.0; SHAPE.len()];
        v[7] = f32::NAN;
        let mut a = vec![0.5; SHAPE.len()];
        let err = euler_step(&mut a, &v, None, -0.1, SHAPE).unwrap_err();
        assert_eq!(
            err,
            IntegrateError::NonFinite {
                operand: Operand::Velocity,
                index: 7,
                step: None
            }
        );
        assert!(a.iter().all(|&x| x == 0.5));
    }

    #[test]
    fn wrong_lengths_are_typed_errors() {
        let mut a = vec![0.0; SHAPE.len()];
        let v = vec![0.0; SHAPE.len() - 1];
        assert!(matches!(
            euler_step(&mut a, &v, None, -0.1, SHAPE),
            Err(IntegrateError::Length {
                operand: Operand::Velocity,
                ..
            })
        ));
    }

    #[test]
    fn loop_reaches_closed_form_of_constant_field() {
        // v = a_noise - a_target is constant along the straight path: Euler is exact.
        let shape = ChunkShape {
            batch: 1,
            horizon: 4,
            dim: 1,
        };
        let noise = vec![1.0f32, -2.0, 0.5, 3.0];
        let target = vec![0.25f32, 0.5, -1.0, 2.0];
        let v: Vec<f32> = noise.iter().zip(&target).map(|(n, t)| n - t).collect();
        for n in [1usize, 7, 100] {
            let mut a = noise.clone();
            integrate(&mut a, shape, n, LoopOptions::default(), |_, _, _| {
                FieldOutput {
                    velocity: v.clone(),
                    modulation: None,
                    per_position: false,
                }
            })
            .unwrap();
            for (x, t) in a.iter().zip(&target) {
                assert!((x - t).abs() < 1e-5, "n={n}: {x} vs {t}");
            }
        }
    }

    #[test]
    fn loop_reports_the_failing_step() {
        let shape = ChunkShape {
            batch: 1,
            horizon: 1,
            dim: 1,
        };
        let mut a = vec![0.0f32];
        let err = integrate(&mut a, shape, 5, LoopOptions::default(), |k, _, _| {
            FieldOutput {
                velocity: vec![if k == 3 { f32::INFINITY } else { 1.0 }],
                modulation: None,
                per_position: false,
            }
        })
        .unwrap_err();
        assert_eq!(
            err,
            IntegrateError::NonFinite {
                operand: Operand::Velocity,
                index: 0,
                step: Some(3)
            }
        );
    }

    #[test]
    fn flow_time_hits_grid_exactly() {
        assert_eq!(flow_time(0, 10), 1.0);
        assert_eq!(flow_time(5, 10), 0.5);
        assert_eq!(flow_time(10, 10), 0.0);
    }
}
