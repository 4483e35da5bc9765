//! The MPC's quadratic program (eqs. 17-19) and its Clarabel solver, in two formulations:
//!
//! - [`Formulation::Sparse`]: states and inputs are variables, the dynamics are equality rows
//!   (z = [u₀, x₁, u₁, x₂, …, u_{N−1}, x_N]); banded and sparse, which is what Clarabel's sparse
//!   LDLᵀ wants.
//! - [`Formulation::Condensed`]: the paper's (eq. 18-19): states eliminated, inputs only, a dense
//!   Hessian H = B_qpᵀ Q B_qp + R.
//! - [`Formulation::Auto`] (the service's): condensed for small patterns, sparse for large ones, as
//!   `brace bench mpc` measured.
//!
//! Move blocking (`mpc.input_blocks`): consecutive horizon steps share one input vector, split where
//! the contacts change, so the default [1, 1, 3, 5] solves 4 input groups instead of 10 (one more
//! per block a stance switch splits) while every step keeps its state, its cost and its contacts.
//! The condensed Hessian, whose factorisation is most of the solve, shrinks with the square of the
//! inputs.
//!
//! A contact out of contact has no inputs at that horizon step (a swing foot is removed from the
//! problem, not forced to zero): single support solves half the foot inputs of double support. The
//! problem's structure is then its contact pattern (which contacts act at each step); one Clarabel
//! solver is kept per pattern seen (walking visits a few dozen: where the stance switch falls in the
//! horizon), and a pattern seen before gets its new data in place (presolve off, structural zeros
//! kept), so only a new pattern pays the setup.
//! Iterations and time are bounded; a solve that does not reach Solved or AlmostSolved, or returns
//! a non-finite value, is an error for the caller's fallback, never a plan.
//!
//! Objective: Σ ½ (x_{k+1} − x_ref)ᵀ Q (x_{k+1} − x_ref) + ½ (u_k − ū_k)ᵀ R (u_k − ū_k), the paper's
//! halved, with the input cost about ū_k, the static weight share (m g / stance feet on each stance
//! foot's F_z) rather than about zero: a cost on the whole force would make the horizon's last inputs
//! sag (they hardly move the states) and the first ones overshoot to make up for it.

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, DVector, Vector3};
use serde::{Deserialize, Serialize};

use crate::srb::{self, Body, Contact, FOOT_INPUTS, HAND_INPUTS, NX, StateMat, StateVec};

pub use brace_core::config::MpcConfig;

/// The contacts at one horizon step: a foot or hand in contact, or `None`.
#[derive(Debug, Clone, Default)]
pub struct StepContacts {
    pub feet: [Option<Contact>; 2],
    pub hands: Vec<Option<Contact>>,
}

/// One MPC problem: the current state, the reference over the horizon, the body, the contacts.
#[derive(Debug, Clone)]
pub struct MpcProblem {
    pub x0: StateVec,
    /// Yaw at which A_c is linearised (the current one), rad.
    pub yaw_rad: f64,
    /// x_ref[1..=N].
    pub reference: Vec<StateVec>,
    pub body: Body,
    pub gravity_m_s2: Vector3<f64>,
    /// Contacts of steps 0..N−1 (what acts during [t_k, t_{k+1})).
    pub steps: Vec<StepContacts>,
}

/// The first step's wrenches and the predicted trajectory.
#[derive(Debug, Clone, Default)]
pub struct MpcSolution {
    /// Per foot (left, right): force and moment on the robot, world frame; zero for a swing foot.
    pub foot_force_world_n: [Vector3<f64>; 2],
    pub foot_moment_world_nm: [Vector3<f64>; 2],
    pub hand_force_world_n: Vec<Vector3<f64>>,
    pub hand_moment_world_nm: Vec<Vector3<f64>>,
    /// Predicted x₁..x_N.
    pub predicted: Vec<StateVec>,
    pub iterations: u32,
    /// Data update plus solve, µs.
    pub solve_us: f64,
    /// Of which Clarabel's solve alone, µs.
    pub solver_us: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MpcError {
    #[error("the problem has {got} steps, the solver was built for {expected}")]
    Shape { expected: usize, got: usize },
    #[error("non-finite problem data: {0}")]
    NotFinite(&'static str),
    #[error("solver ended {status} after {iterations} iterations")]
    Failed { status: String, iterations: u32 },
    #[error("solver data update refused: {0}")]
    Update(String),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Formulation {
    Sparse,
    Condensed,
    /// Per contact pattern, whichever `brace bench mpc` measured faster: condensed up to
    /// [`CONDENSED_MAX_INPUTS`] inputs over the horizon (with the default four blocks, both feet and
    /// a hand throughout are 52), sparse above, where the dense Hessian's factorisation costs more
    /// than the states.
    Auto,
}

/// Above this many inputs over the horizon [`Formulation::Auto`] takes the sparse formulation.
pub const CONDENSED_MAX_INPUTS: usize = 60;

/// A sparse matrix under construction: its pattern is fixed by the first build, later builds only
/// rewrite values (the same entries in the same order).
#[derive(Default)]
struct Triplets {
    rows: Vec<usize>,
    cols: Vec<usize>,
    vals: Vec<f64>,
}

impl Triplets {
    fn push(&mut self, r: usize, c: usize, v: f64) {
        self.rows.push(r);
        self.cols.push(c);
        self.vals.push(v);
    }
    fn clear_values(&mut self) {
        self.rows.clear();
        self.cols.clear();
        self.vals.clear();
    }
    /// CSC with duplicates summed, and for each triplet its slot in nzval.
    fn to_csc(&self, m: usize, n: usize) -> (CscMatrix<f64>, Vec<usize>) {
        let mut order: Vec<usize> = (0..self.vals.len()).collect();
        order.sort_by_key(|&i| (self.cols[i], self.rows[i]));
        let mut colptr = vec![0usize; n + 1];
        let mut rowval = Vec::with_capacity(order.len());
        let mut nzval = Vec::with_capacity(order.len());
        let mut slot = vec![0usize; self.vals.len()];
        let mut last: Option<(usize, usize)> = None;
        for &i in &order {
            let key = (self.cols[i], self.rows[i]);
            if last != Some(key) {
                rowval.push(key.1);
                nzval.push(0.0);
                colptr[key.0 + 1] += 1;
                last = Some(key);
            }
            let s = nzval.len() - 1;
            nzval[s] += self.vals[i];
            slot[i] = s;
        }
        for c in 0..n {
            colptr[c + 1] += colptr[c];
        }
        (CscMatrix::new(m, n, colptr, rowval, nzval), slot)
    }
    fn values_into(&self, slot: &[usize], nz: &mut [f64]) {
        nz.fill(0.0);
        for (v, &s) in self.vals.iter().zip(slot) {
            nz[s] += v;
        }
    }
}

/// Per-step discretised dynamics: x⁺ = A_d x + B_d u + c_d (B_d over the step's active inputs).
struct Discrete {
    ad: StateMat,
    bd: Vec<DMatrix<f64>>,
    cd: StateVec,
}

/// The contacts in play at each horizon step and the input groups: the problem's structure. One bit
/// per slot (left foot, right foot, then the hands), and [`GROUP_START`] on a step that starts an
/// input group.
type Pattern = Vec<u8>;

/// The pattern's flag for a step whose inputs start a new group (move blocking).
const GROUP_START: u8 = 0x80;

/// At most this many hand slots: the pattern's bits hold the feet, the hands and [`GROUP_START`].
pub const MAX_HANDS: usize = 5;

/// A contact slot acting at one step: which slot, its inputs' offset within the step's inputs.
#[derive(Clone, Copy)]
struct ActiveSlot {
    slot: usize,
    offset: usize,
}

fn slot_inputs(slot: usize) -> usize {
    if slot < 2 { FOOT_INPUTS } else { HAND_INPUTS }
}

/// One Clarabel solver for one pattern, with the maps that update its data in place.
struct PatternSolver {
    solver: DefaultSolver<f64>,
    p_slot: Vec<usize>,
    a_slot: Vec<usize>,
    p_nz: Vec<f64>,
    a_nz: Vec<f64>,
    last_used: u64,
}

/// Solvers kept for this many patterns (walking visits a few dozen: where the next stance switch
/// falls in the horizon); the least recently used goes first. Each holds its KKT system, about
/// 65-160 kB (with a hand slot, condensed, to sparse), so the MPC's memory grows by up to 6-15 MB
/// over its first pushes and braces, then stays.
pub const MAX_PATTERNS: usize = 96;

/// The Clarabel-backed MPC.
pub struct Mpc {
    pub config: MpcConfig,
    pub formulation: Formulation,
    /// The formulation of the last solve (Auto resolved).
    used: Formulation,
    /// No time bound (lockstep: answers must not depend on the machine's load).
    pub deterministic: bool,
    hands: usize,
    solvers: std::collections::HashMap<Pattern, PatternSolver>,
    uses: u64,
    /// The last solve's pattern and, per input group, its active contacts and input count.
    pattern: Pattern,
    layout: Vec<Vec<ActiveSlot>>,
    nu: Vec<usize>,
    /// Per input group its number of steps; per horizon step its input group.
    group_len: Vec<usize>,
    step_group: Vec<usize>,
    p_trip: Triplets,
    a_trip: Triplets,
    q_vec: Vec<f64>,
    b_vec: Vec<f64>,
    cones: Vec<SupportedConeT<f64>>,
    n_vars: usize,
    n_rows: usize,
    /// Solver set-ups so far (one per new pattern).
    pub setups: u64,
}

impl Mpc {
    /// An MPC for problems with two feet and `hands` hand slots.
    pub fn new(config: MpcConfig, formulation: Formulation, hands: usize) -> Result<Self, String> {
        config.validate()?;
        if hands > MAX_HANDS {
            return Err(format!("{hands} hand slots: at most {MAX_HANDS}"));
        }
        Ok(Mpc {
            config,
            formulation,
            used: formulation,
            deterministic: false,
            hands,
            solvers: Default::default(),
            uses: 0,
            pattern: Vec::new(),
            layout: Vec::new(),
            nu: Vec::new(),
            group_len: Vec::new(),
            step_group: Vec::new(),
            p_trip: Triplets::default(),
            a_trip: Triplets::default(),
            q_vec: Vec::new(),
            b_vec: Vec::new(),
            cones: Vec::new(),
            n_vars: 0,
            n_rows: 0,
            setups: 0,
        })
    }

    /// Solvers held now, one per contact pattern seen (at most MAX_PATTERNS): the MPC's memory
    /// grows with them until the cache is full, then stays.
    pub fn cached_patterns(&self) -> usize {
        self.solvers.len()
    }

    /// Variables and constraint rows of the last QP.
    pub fn size(&self) -> (usize, usize) {
        (self.n_vars, self.n_rows)
    }

    fn settings(&self) -> DefaultSettings<f64> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .max_iter(self.config.max_iterations)
            .time_limit(if self.deterministic { f64::INFINITY } else { self.config.time_limit_s })
            // Clarabel's default tolerances (1e-8): at 1e-6 a force resting on a bound (the hand's
            // minimum push) came out 2 % off the optimum, more than the cross-check allows.
            .max_threads(1)
            // No iterative refinement of the KKT solves: on these small, well-scaled problems it
            // took a fifth of the solve time (its KKT products) and did not make the optima closer
            // to quadprog's (`brace bench mpc --dump-qp`, 360 QPs of a pushed walk).
            .iterative_refinement_enable(false)
            .build()
            .expect("valid Clarabel settings")
    }

    fn contact(step: &StepContacts, slot: usize) -> Option<&Contact> {
        if slot < 2 { step.feet[slot].as_ref() } else { step.hands.get(slot - 2).and_then(|c| c.as_ref()) }
    }

    /// The pattern of `problem` and its input groups: the configured blocks, each split where the
    /// contacts change inside it (a group's steps share one input vector, so one contact set).
    fn plan_layout(&mut self, problem: &MpcProblem) {
        self.pattern.clear();
        self.layout.clear();
        self.nu.clear();
        self.group_len.clear();
        self.step_group.clear();
        let n = problem.steps.len();
        let blocks = if self.config.input_blocks.is_empty() { vec![1; n] } else { self.config.input_blocks.clone() };
        let mut active_at = Vec::with_capacity(n);
        for step in &problem.steps {
            let mut bits = 0u8;
            let mut active = Vec::new();
            let mut offset = 0;
            for slot in 0..2 + self.hands {
                if Self::contact(step, slot).is_some() {
                    bits |= 1 << slot;
                    active.push(ActiveSlot { slot, offset });
                    offset += slot_inputs(slot);
                }
            }
            self.pattern.push(bits);
            active_at.push((active, offset));
        }
        let mut block_start = 0;
        for len in blocks {
            let block_end = block_start + len;
            let mut k = block_start;
            while k < block_end {
                let mut end = k + 1;
                while end < block_end && self.pattern[end] == self.pattern[k] {
                    end += 1;
                }
                self.pattern[k] |= GROUP_START;
                let (active, nu) = active_at[k].clone();
                self.layout.push(active);
                self.nu.push(nu);
                self.group_len.push(end - k);
                self.step_group.extend(std::iter::repeat_n(self.layout.len() - 1, end - k));
                k = end;
            }
            block_start = block_end;
        }
    }

    /// Number of input groups of the last layout.
    fn groups(&self) -> usize {
        self.nu.len()
    }

    fn discretise(&self, problem: &MpcProblem) -> Discrete {
        let a = srb::state_matrix(problem.yaw_rad);
        let (ad, gamma) = srb::zero_order_hold(&a, self.config.dt_s);
        let cd = gamma * srb::gravity_vector(&problem.gravity_m_s2);
        let bd = problem
            .steps
            .iter()
            .zip(&problem.reference)
            .zip(&self.step_group)
            .map(|((step, xref), &g)| {
                let active = &self.layout[g];
                let com = Vector3::new(xref[3], xref[4], xref[5]);
                let contacts: Vec<&Contact> =
                    active.iter().map(|s| Self::contact(step, s.slot).expect("active")).collect();
                let b = srb::input_matrix(&problem.body, &com, &contacts);
                let bd = gamma * b;
                DMatrix::from_fn(NX, bd.ncols(), |i, j| bd[(i, j)])
            })
            .collect();
        Discrete { ad, bd, cd }
    }

    /// Inequality rows of input group `k` at column `u0` into `a`, their right-hand sides into `b`.
    fn input_rows(&self, k: usize, u0: usize, row: &mut usize, a: &mut Triplets, b: &mut Vec<f64>) {
        let c = &self.config;
        for s in &self.layout[k] {
            let base = u0 + s.offset;
            if s.slot < 2 {
                let (fx, fy, fz, my, mz) = (base, base + 1, base + 2, base + 3, base + 4);
                let mu = c.mu_foot;
                // No F_z ≥ 0 row: the pyramid's ±F_x rows already imply it (μ > 0), and a redundant
                // row costs the interior-point solver as much as any other.
                let rows: [(&[(usize, f64)], f64); 9] = [
                    (&[(fx, 1.0), (fz, -mu)], 0.0),
                    (&[(fx, -1.0), (fz, -mu)], 0.0),
                    (&[(fy, 1.0), (fz, -mu)], 0.0),
                    (&[(fy, -1.0), (fz, -mu)], 0.0),
                    (&[(fz, 1.0)], c.foot_force_max_n),
                    (&[(my, 1.0), (fz, -c.cop_heel_m)], 0.0),
                    (&[(my, -1.0), (fz, -c.cop_toe_m)], 0.0),
                    (&[(mz, 1.0), (fz, -c.yaw_moment_per_normal_force_m)], 0.0),
                    (&[(mz, -1.0), (fz, -c.yaw_moment_per_normal_force_m)], 0.0),
                ];
                for (entries, rhs) in rows {
                    for &(col, v) in entries {
                        a.push(*row, col, v);
                    }
                    b.push(rhs);
                    *row += 1;
                }
            } else {
                let (fnrm, ft, mx) = (base, base + 1, base + 2);
                let mu = c.mu_hand;
                let l = c.hand_moment_per_normal_force_m;
                let rows: [(&[(usize, f64)], f64); 6] = [
                    (&[(fnrm, -1.0)], -c.hand_force_min_n),
                    (&[(fnrm, 1.0)], c.hand_force_max_n),
                    (&[(ft, 1.0), (fnrm, -mu)], 0.0),
                    (&[(ft, -1.0), (fnrm, -mu)], 0.0),
                    (&[(mx, 1.0), (fnrm, -l)], 0.0),
                    (&[(mx, -1.0), (fnrm, -l)], 0.0),
                ];
                for (entries, rhs) in rows {
                    for &(col, v) in entries {
                        a.push(*row, col, v);
                    }
                    b.push(rhs);
                    *row += 1;
                }
            }
        }
    }

    /// The inequality rows of every group's inputs (group g's first input at column `u_at[g]`), from `row`.
    fn all_input_rows(&mut self, u_at: &[usize], row: &mut usize) {
        let mut a = std::mem::take(&mut self.a_trip);
        let mut b = std::mem::take(&mut self.b_vec);
        for (k, &u0) in u_at.iter().enumerate() {
            self.input_rows(k, u0, row, &mut a, &mut b);
        }
        self.a_trip = a;
        self.b_vec = b;
    }

    /// Input weights of group `k` and its ū: the weight shared by the stance feet (F_z only). The
    /// weights count once per step the group holds its inputs, so blocking keeps the objective.
    fn input_cost(&self, problem: &MpcProblem, k: usize) -> (Vec<f64>, Vec<f64>) {
        let steps = self.group_len[k] as f64;
        let (rf, rm) = (self.config.r_force * steps, self.config.r_moment * steps);
        let feet = self.layout[k].iter().filter(|s| s.slot < 2).count();
        let share = if feet > 0 { problem.body.mass_kg * -problem.gravity_m_s2.z / feet as f64 } else { 0.0 };
        let (mut w, mut u) = (Vec::with_capacity(self.nu[k]), vec![0.0; self.nu[k]]);
        for s in &self.layout[k] {
            if s.slot < 2 {
                w.extend_from_slice(&[rf, rf, rf, rm, rm]);
                u[s.offset + 2] = share;
            } else {
                w.extend_from_slice(&[rf, rf, rm]);
            }
        }
        (w, u)
    }

    /// Columns in the sparse formulation: of each group's first input, and of each x_{k+1}. A group's
    /// inputs come just before the states of its steps (z = [u_g0, x₁ … x_{L0}, u_g1, …]): banded.
    fn sparse_columns(&self) -> (Vec<usize>, Vec<usize>) {
        let (mut u_at, mut x_at, mut col) = (Vec::new(), Vec::new(), 0);
        for (&nu, &len) in self.nu.iter().zip(&self.group_len) {
            u_at.push(col);
            col += nu;
            for _ in 0..len {
                x_at.push(col);
                col += NX;
            }
        }
        (u_at, x_at)
    }

    /// Column of each group's first input in the condensed formulation (inputs only).
    fn condensed_columns(&self) -> Vec<usize> {
        self.nu
            .iter()
            .scan(0, |acc, &nu| {
                let at = *acc;
                *acc += nu;
                Some(at)
            })
            .collect()
    }

    /// Builds the sparse formulation's P, q, A, b, cones.
    fn build_sparse(&mut self, problem: &MpcProblem, d: &Discrete) {
        let n = self.config.horizon;
        let (u_at, x_at) = self.sparse_columns();
        self.p_trip.clear_values();
        self.a_trip.clear_values();
        self.q_vec.clear();
        self.b_vec.clear();
        // q in column order: each group's inputs, then its steps' states.
        for (k, (&x_col, xref)) in x_at.iter().zip(&problem.reference).enumerate() {
            let g = self.step_group[k];
            if k == 0 || self.step_group[k - 1] != g {
                let (r, u_nom) = self.input_cost(problem, g);
                for (i, w) in r.iter().enumerate() {
                    self.p_trip.push(u_at[g] + i, u_at[g] + i, *w);
                    self.q_vec.push(-w * u_nom[i]);
                }
            }
            for i in 0..NX {
                self.p_trip.push(x_col + i, x_col + i, self.config.q[i]);
                self.q_vec.push(-self.config.q[i] * xref[i]);
            }
        }
        // Dynamics: x_{k+1} − A_d x_k − B_d u_k = c_d (+ A_d x_0 for k = 0).
        let mut row = 0;
        let ax0 = d.ad * problem.x0;
        for k in 0..n {
            for i in 0..NX {
                self.a_trip.push(row + i, x_at[k] + i, 1.0);
                if k > 0 {
                    for j in 0..NX {
                        if ad_pattern(i, j) {
                            self.a_trip.push(row + i, x_at[k - 1] + j, -d.ad[(i, j)]);
                        }
                    }
                }
                let g = self.step_group[k];
                for j in 0..self.nu[g] {
                    self.a_trip.push(row + i, u_at[g] + j, -d.bd[k][(i, j)]);
                }
                self.b_vec.push(d.cd[i] + if k == 0 { ax0[i] } else { 0.0 });
            }
            row += NX;
        }
        let n_eq = row;
        self.all_input_rows(&u_at, &mut row);
        self.n_vars = x_at[n - 1] + NX;
        self.n_rows = row;
        self.cones = vec![SupportedConeT::ZeroConeT(n_eq), SupportedConeT::NonnegativeConeT(row - n_eq)];
    }

    /// Builds the condensed formulation: X = S x₀ + T U + c, H = Tᵀ Q̄ T + R̄, q = Tᵀ Q̄ (S x₀ + c − X_ref).
    fn build_condensed(&mut self, problem: &MpcProblem, d: &Discrete) {
        let n = self.config.horizon;
        let u_at = self.condensed_columns();
        let n_u: usize = self.nu.iter().sum();
        // The free response (U = 0) and powers of A_d.
        let mut free = Vec::with_capacity(n);
        let mut x = problem.x0;
        for _ in 0..n {
            x = d.ad * x + d.cd;
            free.push(x);
        }
        let mut ad_pow = vec![StateMat::identity(); n];
        for k in 1..n {
            ad_pow[k] = d.ad * ad_pow[k - 1];
        }
        // T block (k, g) = Σ_{j ∈ g, j ≤ k} A_d^{k−j} B_d[j]: the effect of group g's inputs on x_{k+1}.
        let mut t = DMatrix::<f64>::zeros(n * NX, n_u);
        for k in 0..n {
            for j in 0..=k {
                let g = self.step_group[j];
                let blk = ad_pow[k - j] * &d.bd[j];
                let mut view = t.view_mut((k * NX, u_at[g]), (NX, self.nu[g]));
                view += blk;
            }
        }
        let qbar = DVector::from_iterator(n * NX, (0..n).flat_map(|_| self.config.q.iter().copied()));
        let qt = DMatrix::from_fn(n * NX, n_u, |i, j| qbar[i] * t[(i, j)]);
        let mut h = t.transpose() * &qt;
        let mut err = DVector::zeros(n * NX);
        for k in 0..n {
            for i in 0..NX {
                err[k * NX + i] = free[k][i] - problem.reference[k][i];
            }
        }
        let mut g = qt.transpose() * err;
        for k in 0..self.groups() {
            let (r, u_nom) = self.input_cost(problem, k);
            for (i, w) in r.iter().enumerate() {
                h[(u_at[k] + i, u_at[k] + i)] += w;
                g[u_at[k] + i] -= w * u_nom[i];
            }
        }
        self.p_trip.clear_values();
        for c in 0..n_u {
            for rr in 0..=c {
                self.p_trip.push(rr, c, h[(rr, c)]);
            }
        }
        self.q_vec.clear();
        self.q_vec.extend(g.iter());
        self.a_trip.clear_values();
        self.b_vec.clear();
        let mut row = 0;
        self.all_input_rows(&u_at, &mut row);
        self.n_vars = n_u;
        self.n_rows = row;
        self.cones = vec![SupportedConeT::NonnegativeConeT(row)];
    }

    /// Solves `problem`: the first problem of a pattern sets a solver up, later ones update it in place.
    pub fn solve(&mut self, problem: &MpcProblem) -> Result<MpcSolution, MpcError> {
        let started = Instant::now();
        let n = self.config.horizon;
        if problem.steps.len() != n || problem.reference.len() != n {
            return Err(MpcError::Shape { expected: n, got: problem.steps.len().min(problem.reference.len()) });
        }
        if !problem.x0.iter().all(|v| v.is_finite())
            || !problem.reference.iter().all(|x| x.iter().all(|v| v.is_finite()))
            || !problem.yaw_rad.is_finite()
        {
            return Err(MpcError::NotFinite("state or reference"));
        }
        self.plan_layout(problem);
        let d = self.discretise(problem);
        if !d.bd.iter().all(|b| b.iter().all(|v| v.is_finite())) {
            return Err(MpcError::NotFinite("contacts or inertia"));
        }
        self.used = match self.formulation {
            Formulation::Auto if self.nu.iter().sum::<usize>() <= CONDENSED_MAX_INPUTS => Formulation::Condensed,
            Formulation::Auto => Formulation::Sparse,
            f => f,
        };
        match self.used {
            Formulation::Condensed => self.build_condensed(problem, &d),
            _ => self.build_sparse(problem, &d),
        }
        self.uses += 1;
        let (m, nv) = (self.n_rows, self.n_vars);
        if !self.solvers.contains_key(&self.pattern) {
            if self.solvers.len() >= MAX_PATTERNS
                && let Some(oldest) = self.solvers.iter().min_by_key(|(_, s)| s.last_used).map(|(k, _)| k.clone())
            {
                self.solvers.remove(&oldest);
            }
            let (p, p_slot) = self.p_trip.to_csc(nv, nv);
            let (a, a_slot) = self.a_trip.to_csc(m, nv);
            let solver = DefaultSolver::new(&p, &self.q_vec, &a, &self.b_vec, &self.cones, self.settings())
                .map_err(|e| MpcError::Update(format!("{e:?}")))?;
            self.setups += 1;
            let entry = PatternSolver { solver, p_slot, a_slot, p_nz: p.nzval, a_nz: a.nzval, last_used: self.uses };
            self.solvers.insert(self.pattern.clone(), entry);
        } else {
            let entry = self.solvers.get_mut(&self.pattern).expect("checked");
            entry.last_used = self.uses;
            self.p_trip.values_into(&entry.p_slot, &mut entry.p_nz);
            self.a_trip.values_into(&entry.a_slot, &mut entry.a_nz);
            entry
                .solver
                .update_data(&entry.p_nz, &self.q_vec, &entry.a_nz, &self.b_vec)
                .map_err(|e| MpcError::Update(e.to_string()))?;
        }
        let solver = &mut self.solvers.get_mut(&self.pattern).expect("set up above").solver;
        let solve_started = Instant::now();
        solver.solve();
        let solver_us = solve_started.elapsed().as_secs_f64() * 1e6;
        let sol = &solver.solution;
        let iterations = sol.iterations;
        if !matches!(sol.status, SolverStatus::Solved | SolverStatus::AlmostSolved)
            || !sol.x.iter().all(|v| v.is_finite())
        {
            return Err(MpcError::Failed { status: format!("{:?}", sol.status), iterations });
        }
        let z = sol.x.clone();
        let mut out = MpcSolution {
            iterations,
            solver_us,
            hand_force_world_n: vec![Vector3::zeros(); self.hands],
            hand_moment_world_nm: vec![Vector3::zeros(); self.hands],
            ..Default::default()
        };
        let first = &problem.steps[0];
        for s in &self.layout[0] {
            let c = Self::contact(first, s.slot).expect("active");
            let w = &c.wrench_map * DVector::from_column_slice(&z[s.offset..s.offset + slot_inputs(s.slot)]);
            let (f, mo) = (Vector3::new(w[0], w[1], w[2]), Vector3::new(w[3], w[4], w[5]));
            if s.slot < 2 {
                out.foot_force_world_n[s.slot] = f;
                out.foot_moment_world_nm[s.slot] = mo;
            } else {
                out.hand_force_world_n[s.slot - 2] = f;
                out.hand_moment_world_nm[s.slot - 2] = mo;
            }
        }
        out.predicted = match self.used {
            Formulation::Sparse | Formulation::Auto => {
                let (_, x_at) = self.sparse_columns();
                x_at.iter().map(|&c| StateVec::from_column_slice(&z[c..c + NX])).collect()
            }
            Formulation::Condensed => {
                let mut x = problem.x0;
                let u_at = self.condensed_columns();
                (0..n)
                    .map(|k| {
                        let g = self.step_group[k];
                        let u = DVector::from_column_slice(&z[u_at[g]..u_at[g] + self.nu[g]]);
                        let bu = &d.bd[k] * u;
                        x = d.ad * x + StateVec::from_iterator(bu.iter().copied()) + d.cd;
                        x
                    })
                    .collect()
            }
        };
        out.solve_us = started.elapsed().as_secs_f64() * 1e6;
        Ok(out)
    }

    fn last_solver(&self) -> Option<&DefaultSolver<f64>> {
        self.solvers.get(&self.pattern).map(|s| &s.solver)
    }

    /// The formulation the last solve used.
    pub fn used_formulation(&self) -> Formulation {
        self.used
    }

    /// The stacked inputs of the last solve's groups (active contacts only), for cross-checks.
    pub fn last_inputs(&self) -> Option<Vec<f64>> {
        let x = &self.last_solver()?.solution.x;
        Some(match self.used {
            Formulation::Sparse | Formulation::Auto => {
                let (u_at, _) = self.sparse_columns();
                u_at.iter().zip(&self.nu).flat_map(|(&c, &nu)| x[c..c + nu].to_vec()).collect()
            }
            Formulation::Condensed => x.clone(),
        })
    }

    /// The whole solution vector of the last solve.
    pub fn last_solution(&self) -> Option<Vec<f64>> {
        Some(self.last_solver()?.solution.x.clone())
    }

    /// The QP of the last build as dense data: P, q, A, b and the number of equality rows (the first
    /// rows of A), for cross-checks with another solver.
    pub fn last_qp(&self) -> (DMatrix<f64>, Vec<f64>, DMatrix<f64>, Vec<f64>, usize) {
        let nv = self.n_vars;
        let mut p = DMatrix::zeros(nv, nv);
        for ((&r, &c), &v) in self.p_trip.rows.iter().zip(&self.p_trip.cols).zip(&self.p_trip.vals) {
            p[(r, c)] += v;
            if r != c {
                p[(c, r)] += v;
            }
        }
        let mut a = DMatrix::zeros(self.n_rows, nv);
        for ((&r, &c), &v) in self.a_trip.rows.iter().zip(&self.a_trip.cols).zip(&self.a_trip.vals) {
            a[(r, c)] += v;
        }
        let n_eq = match self.cones.first() {
            Some(SupportedConeT::ZeroConeT(k)) => *k,
            _ => 0,
        };
        (p, self.q_vec.clone(), a, self.b_vec.clone(), n_eq)
    }
}

/// The structural non-zeros of A_d = I + A_c dt (A_c² = 0): the diagonal, θ ← ω (3 × 3), p ← ṗ.
fn ad_pattern(i: usize, j: usize) -> bool {
    i == j || (i < 3 && (6..9).contains(&j)) || ((3..6).contains(&i) && j == i + 6)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn body() -> Body {
        Body { mass_kg: 20.0, inertia_world_kg_m2: Matrix3::new(1.1, 0.0, 0.02, 0.0, 1.0, 0.0, 0.02, 0.0, 0.25) }
    }

    /// Standing still on both feet (or one), the reference equal to the state.
    fn at_rest(n: usize, feet: [bool; 2], hand: bool) -> MpcProblem {
        let mut x0 = StateVec::zeros();
        x0[3] = 0.03;
        x0[5] = 0.69;
        let foot = |y: f64| Contact::line_foot(Vector3::new(0.03, y, 0.0), 0.0);
        let step = StepContacts {
            feet: [feet[0].then(|| foot(0.1)), feet[1].then(|| foot(-0.1))],
            hands: if hand {
                vec![Some(Contact::hand_on_wall(Vector3::new(0.03, 0.5, 0.9), -Vector3::y()))]
            } else {
                vec![]
            },
        };
        MpcProblem {
            x0,
            yaw_rad: 0.0,
            reference: vec![x0; n],
            body: body(),
            gravity_m_s2: Vector3::new(0.0, 0.0, -9.81),
            steps: vec![step; n],
        }
    }

    /// A pushed state: moving sideways and rolling, in single support on the right foot.
    fn pushed(n: usize, hand: bool) -> MpcProblem {
        let mut p = at_rest(n, [false, true], hand);
        p.x0[0] = 0.05;
        p.x0[6] = 0.4;
        p.x0[10] = 0.35;
        p
    }

    /// The defaults with a time bound no test machine misses (tests check answers, not speed).
    fn config() -> MpcConfig {
        MpcConfig { time_limit_s: 5.0, ..MpcConfig::default() }
    }

    fn solve(formulation: Formulation, problem: &MpcProblem, hands: usize) -> (Mpc, MpcSolution) {
        let mut mpc = Mpc::new(config(), formulation, hands).unwrap();
        let sol = mpc.solve(problem).unwrap();
        (mpc, sol)
    }

    #[test]
    fn at_rest_the_feet_carry_the_weight_and_nothing_else() {
        for formulation in [Formulation::Sparse, Formulation::Condensed] {
            let (_, sol) = solve(formulation, &at_rest(10, [true, true], false), 0);
            let total: Vector3<f64> = sol.foot_force_world_n.iter().sum();
            assert!((total.z - 20.0 * 9.81).abs() < 0.5, "{formulation:?}: Σ F_z = {} N", total.z);
            assert!(total.x.abs() < 0.5 && total.y.abs() < 0.5, "{total}");
            // Symmetric feet share the weight.
            assert!((sol.foot_force_world_n[0].z - sol.foot_force_world_n[1].z).abs() < 1.0);
            let drift = (sol.predicted[9] - at_rest(10, [true, true], false).x0).norm();
            assert!(drift < 1e-3, "the prediction stays at rest: {drift}");
        }
    }

    #[test]
    fn the_optimum_satisfies_every_constraint() {
        for (formulation, hand) in
            [(Formulation::Sparse, false), (Formulation::Sparse, true), (Formulation::Condensed, true)]
        {
            let problem = pushed(10, hand);
            let (mpc, _) = solve(formulation, &problem, hand as usize);
            let (_, _, a, b, n_eq) = mpc.last_qp();
            let z = mpc.last_solution().unwrap();
            let az = &a * DVector::from_column_slice(&z);
            for i in 0..a.nrows() {
                let slack = b[i] - az[i];
                if i < n_eq {
                    assert!(slack.abs() < 1e-6, "{formulation:?}: dynamics row {i} off by {slack}");
                } else {
                    assert!(slack > -1e-6, "{formulation:?}: inequality row {i} violated by {}", -slack);
                }
            }
            // The same from the physical side: friction, unilateral, CoP limits of the first step.
            let c = config();
            let (_, sol) = solve(formulation, &problem, hand as usize);
            let f = sol.foot_force_world_n[1];
            assert!(f.z > 0.0 && f.x.abs() <= c.mu_foot * f.z + 1e-6 && f.y.abs() <= c.mu_foot * f.z + 1e-6);
            assert_eq!(sol.foot_force_world_n[0], Vector3::zeros(), "the swing foot pushes nothing");
            if hand {
                let h = sol.hand_force_world_n[0];
                assert!(-h.y >= c.hand_force_min_n - 1e-6 && -h.y <= c.hand_force_max_n + 1e-6, "{h}");
            }
        }
    }

    #[test]
    fn auto_takes_condensed_for_few_inputs_and_sparse_for_many() {
        // Unblocked: single support's 50 inputs condensed, double support's 100 sparse.
        let unblocked = MpcConfig { input_blocks: vec![], ..config() };
        let mut mpc = Mpc::new(unblocked, Formulation::Auto, 0).unwrap();
        let single = mpc.solve(&pushed(10, false)).unwrap();
        assert_eq!(mpc.used_formulation(), Formulation::Condensed);
        mpc.solve(&at_rest(10, [true, true], false)).unwrap();
        assert_eq!(mpc.used_formulation(), Formulation::Sparse);
        // With the default blocks double support has 50 inputs: condensed.
        let mut blocked = Mpc::new(config(), Formulation::Auto, 0).unwrap();
        blocked.solve(&at_rest(10, [true, true], false)).unwrap();
        assert_eq!(blocked.used_formulation(), Formulation::Condensed);
        let mut sparse = Mpc::new(MpcConfig { input_blocks: vec![], ..config() }, Formulation::Sparse, 0).unwrap();
        let sparse = sparse.solve(&pushed(10, false)).unwrap();
        assert!((single.foot_force_world_n[1] - sparse.foot_force_world_n[1]).norm() < 1e-3);
        assert!((single.predicted[9] - sparse.predicted[9]).norm() < 1e-6);
    }

    #[test]
    fn sparse_and_condensed_find_the_same_optimum() {
        let problem = pushed(10, true);
        for blocks in [vec![], MpcConfig::default().input_blocks] {
            let config = MpcConfig { input_blocks: blocks.clone(), ..config() };
            let mut sparse = Mpc::new(config.clone(), Formulation::Sparse, 1).unwrap();
            let mut condensed = Mpc::new(config, Formulation::Condensed, 1).unwrap();
            let (xs, xc) = (sparse.solve(&problem).unwrap(), condensed.solve(&problem).unwrap());
            let (us, uc) = (sparse.last_inputs().unwrap(), condensed.last_inputs().unwrap());
            assert_eq!(us.len(), uc.len());
            let scale = us.iter().map(|v| v.abs()).fold(0.0, f64::max);
            let worst = us.iter().zip(&uc).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(worst <= 1e-4 * scale, "blocks {blocks:?}: worst input difference {worst} of {scale}");
            assert!((xs.predicted[9] - xc.predicted[9]).norm() < 1e-4, "blocks {blocks:?}: same prediction");
        }
    }

    /// Problem with the stance on the right foot for steps 0..switch and on the left one after.
    fn stance_switch_at(switch: usize) -> MpcProblem {
        let mut p = pushed(10, false);
        let left = Contact::line_foot(Vector3::new(0.15, 0.1, 0.0), 0.0);
        for step in &mut p.steps[switch..] {
            step.feet = [Some(left.clone()), None];
        }
        p
    }

    #[test]
    fn move_blocking_holds_inputs_over_its_blocks_and_splits_them_at_contact_changes() {
        let blocked = MpcConfig { input_blocks: vec![1, 1, 2, 3, 3], ..config() };
        let mut mpc = Mpc::new(blocked.clone(), Formulation::Sparse, 0).unwrap();
        mpc.solve(&at_rest(10, [true, true], false)).unwrap();
        assert_eq!(mpc.size(), (5 * 10 + 10 * 12, 10 * 12 + 5 * 18), "five input groups on two feet");
        // The stance switches inside the block of steps 4..=6: it splits into {4} and {5, 6}.
        mpc.solve(&stance_switch_at(5)).unwrap();
        assert_eq!(mpc.group_len, vec![1, 1, 2, 1, 2, 3]);
        assert_eq!(mpc.size(), (6 * 5 + 10 * 12, 10 * 12 + 6 * 9));
        // A held input is one vector: replaying the sparse solution's inputs through the dynamics,
        // each group's inputs at each of its steps, gives its predicted states.
        let problem = stance_switch_at(5);
        let sol = mpc.solve(&problem).unwrap();
        let d = mpc.discretise(&problem);
        let (u_at, _) = mpc.sparse_columns();
        let z = mpc.last_solution().unwrap();
        let mut x = problem.x0;
        for k in 0..10 {
            let g = mpc.step_group[k];
            let u = DVector::from_column_slice(&z[u_at[g]..u_at[g] + mpc.nu[g]]);
            let bu = &d.bd[k] * u;
            x = d.ad * x + StateVec::from_iterator(bu.iter().copied()) + d.cd;
            assert!((x - sol.predicted[k]).norm() < 1e-6, "step {k}");
        }
        // Blocks of one step are no blocking at all.
        let ones = MpcConfig { input_blocks: vec![1; 10], ..config() };
        let none = MpcConfig { input_blocks: vec![], ..config() };
        let a = Mpc::new(ones, Formulation::Sparse, 0).unwrap().solve(&problem).unwrap();
        let b = Mpc::new(none, Formulation::Sparse, 0).unwrap().solve(&problem).unwrap();
        assert_eq!(a.foot_force_world_n, b.foot_force_world_n);
        // Blocking costs the objective little: the first step's force moves by a few percent at most.
        let f_blocked = sol.foot_force_world_n[1];
        assert!((f_blocked - b.foot_force_world_n[1]).norm() < 0.05 * b.foot_force_world_n[1].norm());
    }

    #[test]
    fn a_pushed_robot_gets_forces_against_the_push() {
        let (_, sol) = solve(Formulation::Sparse, &pushed(10, false), 0);
        // Moving to +y and rolling to +x: the stance foot pushes toward −y.
        assert!(sol.foot_force_world_n[1].y < -1.0, "{}", sol.foot_force_world_n[1]);
        let (_, with_hand) = solve(Formulation::Sparse, &pushed(10, true), 1);
        assert!(with_hand.hand_force_world_n[0].y < -5.0, "the wall pushes back: {}", with_hand.hand_force_world_n[0]);
        assert!(
            with_hand.predicted[9][10].abs() < sol.predicted[9][10].abs(),
            "the hand helps stop the sideways motion"
        );
    }

    #[test]
    fn solves_reuse_the_solver_and_a_bounded_solve_is_an_error() {
        let unblocked = MpcConfig { input_blocks: vec![], ..config() };
        let mut mpc = Mpc::new(unblocked.clone(), Formulation::Sparse, 0).unwrap();
        let first = mpc.solve(&pushed(10, false)).unwrap();
        let mut harder = pushed(10, false);
        harder.x0[10] = 0.6; // faster sideways
        harder.x0[6] = 0.5; // and rolling
        let second = mpc.solve(&harder).unwrap();
        assert_eq!(mpc.setups, 1, "the same contact pattern reuses its solver");
        let fresh = Mpc::new(unblocked, Formulation::Sparse, 0).unwrap().solve(&harder).unwrap();
        let diff = (second.foot_force_world_n[1] - fresh.foot_force_world_n[1]).norm();
        assert!(diff < 1e-4 * fresh.foot_force_world_n[1].norm(), "in-place update: {diff} N apart");
        assert!(first.iterations > 0 && (first.foot_force_world_n[1] - second.foot_force_world_n[1]).norm() > 1.0);
        mpc.solve(&at_rest(10, [true, true], false)).unwrap();
        assert_eq!(mpc.setups, 2, "double support is another pattern");
        let (vars, rows) = mpc.size();
        assert_eq!((vars, rows), (10 * (10 + 12), 10 * 12 + 10 * 18), "double support: both feet at every step");
        mpc.solve(&harder).unwrap();
        assert_eq!(mpc.size(), (10 * (5 + 12), 10 * 12 + 10 * 9), "single support: the swing foot is not in the QP");
        let tight = MpcConfig { max_iterations: 1, ..config() };
        let err = Mpc::new(tight, Formulation::Sparse, 0).unwrap().solve(&pushed(10, false)).unwrap_err();
        assert!(matches!(err, MpcError::Failed { .. }), "{err}");
        let mut bad = pushed(10, false);
        bad.x0[4] = f64::NAN;
        assert_eq!(mpc.solve(&bad).unwrap_err(), MpcError::NotFinite("state or reference"));
        assert!(matches!(mpc.solve(&pushed(5, false)), Err(MpcError::Shape { .. })));
    }

    #[test]
    fn the_solver_cache_keeps_at_most_max_patterns_dropping_the_least_recently_used() {
        // Distinct contact patterns: the first five steps' feet from the base-3 digits of i (both,
        // left, right), the rest on both feet.
        let problem = |i: usize| {
            let mut p = at_rest(10, [true, true], false);
            let foot = |y: f64| Some(Contact::line_foot(Vector3::new(0.03, y, 0.0), 0.0));
            for (k, step) in p.steps.iter_mut().take(5).enumerate() {
                step.feet = match (i / 3usize.pow(k as u32)) % 3 {
                    0 => [foot(0.1), foot(-0.1)],
                    1 => [foot(0.1), None],
                    _ => [None, foot(-0.1)],
                };
            }
            p
        };
        let mut mpc = Mpc::new(config(), Formulation::Auto, 0).unwrap();
        let count = MAX_PATTERNS + 8;
        for i in 0..count {
            mpc.solve(&problem(i)).unwrap();
        }
        assert_eq!(mpc.setups, count as u64, "each pattern sets up its solver");
        assert_eq!(mpc.cached_patterns(), MAX_PATTERNS, "bounded: the memory stops growing there");
        mpc.solve(&problem(count - 1)).unwrap();
        assert_eq!(mpc.setups, count as u64, "a recent pattern is kept");
        mpc.solve(&problem(0)).unwrap();
        assert_eq!(mpc.setups, count as u64 + 1, "the oldest went first and is set up again");
        assert_eq!(mpc.cached_patterns(), MAX_PATTERNS);
    }
}
