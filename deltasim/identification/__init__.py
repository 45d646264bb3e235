"""Parameter identification from run logs the way a real robot is identified.

One room per step: `drive` (what a drive provides), `model` (filtered data, observation matrix,
excitation), `instruments` (the identified model simulated in closed loop), `estimators` (RLS,
LS, WLS, IV), `procedure` (`identify`), `report`. The names listed below are importable from
`deltasim.identification`, each room imported when first needed (`deltasim.lazy`).

Only what a real drive provides is used: the measured joint angles (``/state.alpha_measured_rad``),
the measured joint velocity when the log's metadata says the robot has a velocity sensor
(``/state.alpha_dot_measured_rad_s``), and the commanded torque (``/control.torque_nm``). The
simulator's true state (``alpha_rad``, MuJoCo's platform position) and the scenario's external
disturbance are never read; the platform's position, velocity and acceleration come from the
forward kinematics of the filtered angles.

The inverse dynamic identification model (IDIM): a dynamic model of `deltasim.dynamics`
(`PaperModel`, eq. 20, or `PhysicalModel`, eq. 14-15) gives τ = W(q, q̇, q̈) θ; W is evaluated on
the angles after the position filter, then W and τ go through the same parallel filter and
decimation (`deltasim.differentiation.IdentificationFilter`, cut-offs from the closed-loop
bandwidth), and the rows of every log are stacked (several logs of the same robot and control
rate may be stacked). θ is estimated by

* ``ls``: ordinary least squares; ``wls``: weighted least squares, each joint of each log weighted
  by the inverse of its residual standard deviation (Gautier's WLS);
* ``iv``: instrumental variables (IDIM-IV, Janot et al. 2014): the instruments are the observation
  matrix of a *simulated* robot that obeys the model identified so far, driven by the same
  controller (gains, CTC parameters, velocity signal, from the log's metadata) along the logged
  reference in closed loop; its state is noise-free, so the instruments are uncorrelated with the
  sensor noise that biases least squares. Started from WLS and iterated until the estimate
  settles (Gautier, Janot, Vandanjon 2013);
* ``rls``: recursive least squares, eq. (16)-(19), with a forgetting factor and P(0) = δ I.

The standard deviations are σ̂² (WᵀW)⁻¹ of the weighted rows (for IV the sandwich
σ̂² (VᵀW)⁻¹VᵀV(WᵀV)⁻¹, which is the same when V = W), σ̂² the residual variance; relative
deviations above `POORLY_EXCITED_PERCENT` (and ten times the best one) name the poorly excited
parameters.

How eq. (17)-(19) are read
--------------------------
The printed equations are garbled (a ψ(k−1) in the denominators, a ``+`` and a stray e(k) in
the covariance update). They are read as the standard RLS of Ljung (1999), eq. (11.47), which
is what the symbols name: with the sample's regressor Ψ(k) (p × m, y(k) = Ψ(k)ᵀ θ, m = 3
joint rows at once),

    e(k) = y(k) − Ψ(k)ᵀ θ̂(k−1)                                  (19)
    K(k) = P(k−1) Ψ(k) [λ I + Ψ(k)ᵀ P(k−1) Ψ(k)]⁻¹
    θ̂(k) = θ̂(k−1) + K(k) e(k)                                   (17)
    P(k) = [P(k−1) − K(k) Ψ(k)ᵀ P(k−1)] / λ                      (18)

With λ = 1 and P(0) → ∞ this equals batch least squares exactly; with finite δ the estimate is
that of a ridge prior ‖θ − θ̂(0)‖²/δ, negligible for δ ≫ 1/σ_min(Y)².

Validation measure (eq. 22, garbled in print): NRMSE = 1 − ‖x − x_ref‖ / ‖x_ref − mean(x_ref)‖
per joint (1 is a perfect fit, 0 is no better than the mean), x the model's torque W θ, x_ref
the logged torque, both through the parallel filter (the torque above the band is sensor noise
that the closed loop turned into torque, which no model of the robot predicts).

References
----------
Angel & Viola (2018), eq. (16)-(22), Tables 2-3. L. Ljung, System Identification (1999),
Section 11.2. M. Gautier, "Dynamic identification of robots with power model", ICRA 1997.
M. Gautier, A. Janot, P.-O. Vandanjon, "A new closed-loop output error method for parameter
identification of robot dynamics", IEEE TCST 21 (2013) 428-444. A. Janot, P.-O. Vandanjon,
M. Gautier, "A generic instrumental variable approach for industrial robot identification",
IEEE TCST 22 (2014) 132-145.
"""


from deltasim.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "drive": ("ClosedLoop", "DriveLog", "drive_log", "read_drive_log"),
    "estimators": ("POORLY_EXCITED_PERCENT", "LeastSquaresResult", "RLSResult", "batch_least_squares", "group_weights",
                   "instrumental_variables", "poorly_excited", "recursive_least_squares"),
    "instruments": ("SimulatedRun", "instruments", "simulate_model"),
    "model": ("SCALED_CONDITION_WARNING", "IdentificationData", "Observation", "check_excitation", "condition_number",
              "identification_data", "load_identification_data", "make_model", "observe", "stack"),
    "procedure": ("IdentificationResult", "identify", "nrmse", "write_parameter_file"),
    "report": ("PAPER_TABLE2", "PAPER_TABLE3", "format_estimates", "format_nrmse", "plot_predictions"),
    "deltasim.differentiation": ("IdentificationFilter",),
})
