/*
 * hil_core.h - the TWPTR controller core: estimator, one-step nonlinear MPC (upper layer),
 * time-delay control and motor inversion (lower layer).
 *
 * Portable C99: no AVR headers, no malloc; the step in fixed point (integers only), float
 * at init. The same sources are built for the
 * host (a shared library that Python loads for software-in-the-loop runs) and for the
 * ATmega328P firmware. Python mirrors hil_params_t, hil_sensor_t and hil_output_t with
 * ctypes (hil_bench/core.py); hil_core_fields() and hil_core_constants() (hil_layout.c) let
 * it check every field's offset and size and every constant it shares with the core.
 */
#ifndef HIL_CORE_H
#define HIL_CORE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Longest motor delay (samples) the torque history can align to. */
#define HIL_MAX_DELAY 6
#define HIL_HIST_LEN  (HIL_MAX_DELAY + 2)

/* Controller modes (hil_params_t.mode). */
#define HIL_MODE_NONE     0u /* duty always 0: the open-loop plant (paper Fig. 9) */
#define HIL_MODE_MPC      1u /* upper layer only */
#define HIL_MODE_MPC_TDC  2u /* upper layer + time-delay control */
#define HIL_MODE_HMPC     3u /* horizon MPC with the motors' limits (upper layer) only */
#define HIL_MODE_HMPC_TDC 4u /* horizon MPC + time-delay control */

/* The horizon MPC's decision: the summed torque over at most this many input blocks. */
#define HIL_QP_MAX_BLOCKS 8
/* Fixed point of the QP's iterates: Q12 of the unit torque (qp.u_scale), so +-1 is +-4096
 * and the momentum's overshoot (< 3) fits an int16; its matrix and momentum are Q15. */
#define HIL_QP_ONE 4096

/* Motor types (hil_params_t.motor_type). */
#define HIL_MOTOR_SERIES 0u /* series-wound: tau = K i|i|, EMF = K |i| w (paper eq. 25-31) */
#define HIL_MOTOR_PM     1u /* permanent magnet: tau = K i, EMF = Ke w */

/* Pitch estimators (hil_params_t.est_kind; docs/controller.md). */
#define HIL_EST_COMPLEMENTARY 0u /* accelerometer compensated by the model's x'' */
#define HIL_EST_KINEMATIC     1u /* compensated by the measured kinematics, innovation gate */

/* The current the lower layer's voltage starts from (hil_params_t.current_kind). */
#define HIL_CURRENT_COMMANDED 0u /* the last commanded current flows (eq. 30 as is) */
#define HIL_CURRENT_OBSERVED  1u /* the motor-current observer's prediction */

/* Duty in Q15: +-HIL_DUTY_FULL_SCALE = +-100 % PWM (hil_output_t.duty, on the wire). */
#define HIL_DUTY_FULL_SCALE 32767

/* Output flags (hil_output_t.flags; ACTUATE and STATUS carry them). */
#define HIL_FLAG_BALANCING   0x01u /* closed-loop control active */
#define HIL_FLAG_SATURATED   0x02u /* current limit or duty limit clipped the command */
#define HIL_FLAG_TILT_CUTOFF 0x04u /* |pitch estimate| beyond tilt_cutoff: motors off */
#define HIL_FLAG_FAILSAFE    0x08u /* set by the firmware when frames stop (not by the core) */

/* Stages of hil_ctrl_step, in the order it runs them, for the cycle profile: the AVR build
 * marks each stage's start by writing its number to GPIOR0 (HIL_MARK in hil_core.c), and
 * the virtual MCU's --profile counts the cycles between marks (docs/firmware.md). */
#define HIL_STAGE_END       0u /* the step is over */
#define HIL_STAGE_TDC       1u /* h_hat: the pitch dynamics the model missed over [k-1, k] */
#define HIL_STAGE_ESTIMATOR 2u /* pitch, rate and speed from the sensors */
#define HIL_STAGE_PREDICTOR 3u /* RK4 over the 1 + predict_delay periods until the command acts */
#define HIL_STAGE_UPPER     4u /* desired pitch acceleration and its torque, TDC's correction */
#define HIL_STAGE_MOTOR     5u /* torque -> current -> voltage -> duty */
#define HIL_STAGE_OUTPUT    6u /* history, state for the next step, duty in Q15 */
#define HIL_STAGE_QP        7u /* hmpc: the QP's box and gradient (in the upper layer) */
#define HIL_STAGE_FGM       8u /* hmpc: the QP's fast-gradient iterations */

/* HIL_MARK(stage): the step enters a stage. The AVR build defines it (avr/hil_mark.h, put
 * in front of every source by the Makefile) as one write to GPIOR0, which the virtual
 * MCU's --profile times, so the firmware that is profiled is the one that ships. Elsewhere
 * it is nothing. */
#ifndef HIL_MARK
#define HIL_MARK(stage) ((void)0)
#endif

/* The step's fixed-point formats: a quantity is its int32 value / 2^Q (docs/firmware.md,
 * "Fixed point"). hil_output_t carries them; hil_output_diag() turns them into SI floats. */
#define HIL_Q_ANGLE   28 /* pitch [rad]: +-8 rad */
#define HIL_Q_RATE    24 /* pitch rate, motor speed [rad/s], axle speed [m/s]: +-128 */
#define HIL_Q_ACCEL   20 /* pitch [rad/s^2] and axle [m/s^2] acceleration: +-2048 */
#define HIL_Q_TORQUE  16 /* torque [N m]: +-32768 */
#define HIL_Q_CURRENT 16 /* current [A]: +-32768 */
#define HIL_Q_VOLTAGE 16 /* voltage [V]: +-32768 */
/* hil_output_t.i_obs when the observer is off (NaN in hil_diag_t). */
#define HIL_I_OBS_OFF INT32_MIN

/* The QP's fixed-point interface: the control step's formats. */
#define HIL_QP_Q_PITCH  HIL_Q_ANGLE
#define HIL_QP_Q_SPEED  HIL_Q_RATE
#define HIL_QP_Q_TORQUE HIL_Q_TORQUE
/* The gradient's products land in this Q (of u_scale): an input's Q plus its mantissa's
 * exponent, minus its shift and the 17 of the split (hil_qp.c), is HIL_QP_Q_GRAD. */
#define HIL_QP_Q_GRAD 21

/* The horizon MPC's condensed QP over the blocks' summed torques w (in units of u_scale):
 *   minimise 1/2 w'Hw + (F s - c H 1)'w  subject to  lo <= w <= hi,
 * s the predicted state (theta, x', theta'), c TDC's share of the torque. Computed offline
 * from config/ (hil_bench/hmpc.py: H, F and the Riccati terminal cost; docs/controller.md)
 * and solved by projected fast-gradient iterations with a step of its own for each block
 * (Jacobi preconditioning: the decision scaled by D = diag(H)^-1/2, which keeps the box a
 * box), w+ = clip(M y - q), M = I - D^2 H / L, L = D H D's largest eigenvalue, q = D^2 (F s
 * - c H 1) / L. All of it in fixed point, designed offline, and so is the torque box. */
typedef struct {
	int16_t m[HIL_QP_MAX_BLOCKS][HIL_QP_MAX_BLOCKS]; /* I - D^2 H / L, Q15 */
	/* q's coefficients of (pitch, axle speed, pitch rate, c [N m]): mantissas, each
	 * column with an exponent of its own; input j enters shifted right by shift[j] (left
	 * if < 0), so that every product lands in HIL_QP_Q_GRAD */
	int16_t g[HIL_QP_MAX_BLOCKS][4];
	int8_t shift[4];
	float u_scale;                   /* summed torque of w = 1 [N m] (for the bindings) */
	int16_t beta;                    /* momentum, Q15 */
	uint8_t blocks;                  /* decision blocks, <= HIL_QP_MAX_BLOCKS */
	uint8_t iterations;              /* fast-gradient iterations a step */
	uint8_t next[HIL_QP_MAX_BLOCKS]; /* warm start: the block that holds the sample after
	                                  * this block's first one in the last plan */
	/* The box (hil_qp_box): a = v_bat / (R i_max) in Q12, rounded down, and the motor
	 * speed's coefficient k (series K / R, pm Ke / (R i_max)) as k_hi 2^15 + k_lo =
	 * k 2^(k_sh + 19), rounded down, k_hi in [2^14, 2^15): k w comes in Q(k_sh + 12). */
	int32_t a;
	int16_t k_hi, k_lo;
	int16_t u_q; /* the torque: w (Q12) u_q >> u_shift is Q16 N m */
	uint8_t u_shift;
	uint8_t k_sh;
	uint8_t series; /* the motor is series-wound (HIL_MOTOR_SERIES) */
	uint8_t pad[3];
} hil_qp_t;

/* Parameters, all SI units. Filled from config/ (the one source of truth). */
typedef struct {
	/* The controller's model of the vehicle (paper Table 1; the plant may differ). */
	float M;   /* body mass without wheels [kg] */
	float m;   /* mass of one wheel [kg] */
	float l;   /* axle to body centre of gravity [m] */
	float Ip;  /* body pitch inertia about its own COG [kg m^2] */
	float Iw;  /* inertia of one wheel [kg m^2] */
	float r;   /* wheel radius [m] */
	float g;   /* gravity [m/s^2] */
	float b_m; /* viscous friction body-wheel, both wheels [N m s/rad] */
	float b_w; /* rolling friction, both wheels [N m s/rad] */
	/* Motor (per wheel) and H-bridge. */
	float K;     /* series: tau = K i|i| [N m/A^2]; pm: tau = K i [N m/A] */
	float Ke;    /* pm back-EMF constant [V s/rad] (series uses K) */
	float R;     /* winding resistance [ohm] */
	float L;     /* winding inductance [H] */
	float v_bat; /* battery voltage [V] */
	float i_max; /* current limit [A] */
	/* Sampling and sensor scales. */
	float T;                /* sample period [s] */
	float gyro_lsb_per_dps; /* gyro scale [LSB/(deg/s)] */
	float acc_lsb_per_g;    /* accelerometer scale [LSB/g], g = 9.80665 m/s^2 */
	float acc_height;       /* accelerometer height above the axle [m] */
	float enc_cpr;          /* encoder counts per wheel revolution (relative to body) */
	/* Estimator. */
	float comp_tau;    /* complementary filter time constant [s] */
	float speed_alpha; /* wheel-speed low-pass: weight of the newest sample (0, 1] */
	float est_gate;    /* kinematic: the filtered innovation's gate, tangent of its angle */
	float innov_alpha; /* kinematic: low-pass on the innovation: weight of the newest (0, 1] */
	float obs_gain;    /* current observer: share of the measured torque error corrected a
	                    * sample [0, 1] (0: open loop) */
	/* Upper layer: desired pitch acceleration at the predicted state,
	 * theta''_des = -(k_pitch theta + k_rate theta' + k_speed x'). */
	float k_pitch; /* [1/s^2] */
	float k_rate;  /* [1/s] */
	float k_speed; /* [rad/(m s)] */
	/* Lower layer: time-delay control. */
	float tdc_gain;        /* fraction of the estimate h_hat fed back, [0, 1] */
	float tdc_alpha;       /* low-pass on h_hat: weight of the newest sample (0, 1] */
	float h_max;           /* clamp on |h_hat| [rad/s^2] */
	float tilt_cutoff;     /* motors off beyond this |pitch estimate| [rad] */
	hil_qp_t qp;           /* the horizon MPC (hmpc modes; blocks = 0 otherwise) */
	uint16_t est_recover;  /* kinematic: samples outside the gate before it lets them in */
	uint8_t mode;          /* HIL_MODE_* */
	uint8_t motor_type;    /* HIL_MOTOR_* */
	uint8_t predict_delay; /* motor delay the MPC predictor assumes [samples] (paper: 0) */
	uint8_t tdc_delay;     /* motor delay [samples] that TDC and the accelerometer
	                        * compensation align the torque history to */
	uint8_t est_kind;      /* HIL_EST_* */
	uint8_t current_kind;  /* HIL_CURRENT_* */
} hil_params_t;

/* Raw sensor values of one sample, as the real parts give them. */
typedef struct {
	int16_t gyro;  /* pitch rate, +forward */
	int16_t acc_x; /* specific force along the body's forward axis */
	int16_t acc_z; /* specific force along the body's up axis */
	int16_t pad;
	int32_t enc_l; /* wheel angle relative to the body, counts */
	int32_t enc_r;
} hil_sensor_t;

/* Result of one control step: the duty to apply and diagnostics in fixed point. */
typedef struct {
	int16_t duty[2]; /* left, right; Q15 (HIL_DUTY_FULL_SCALE) */
	uint8_t flags;   /* HIL_FLAG_* */
	uint8_t pad[3];
	int32_t pitch;      /* estimated pitch, HIL_Q_ANGLE */
	int32_t pitch_rate; /* estimated pitch rate, HIL_Q_RATE */
	int32_t speed;      /* estimated axle speed x', HIL_Q_RATE */
	int32_t pred_pitch; /* predicted state where the new command will act (as above) */
	int32_t pred_rate;
	int32_t pred_speed;
	int32_t accel_des; /* desired pitch acceleration at that state, HIL_Q_ACCEL */
	int32_t tau_mpc;   /* upper layer torque, both wheels, HIL_Q_TORQUE */
	int32_t h_hat;     /* TDC estimate of the unknown pitch dynamics, HIL_Q_ACCEL */
	int32_t tau_cmd;   /* total torque demand after TDC and limits, HIL_Q_TORQUE */
	int32_t i_cmd;     /* current demand per wheel, HIL_Q_CURRENT */
	int32_t v_cmd;     /* voltage demand per wheel, HIL_Q_VOLTAGE */
	int32_t i_obs;     /* observed current per wheel at the sample, HIL_Q_CURRENT
	                    * (HIL_I_OBS_OFF unless [lower] current = "observed") */
} hil_output_t;

/* The same in SI units, float (hil_output_diag; the float reference step gives it too). */
typedef struct {
	int16_t duty[2];
	uint8_t flags;
	uint8_t pad[3];
	float pitch;      /* [rad] */
	float pitch_rate; /* [rad/s] */
	float speed;      /* [m/s] */
	float pred_pitch;
	float pred_rate;
	float pred_speed;
	float accel_des; /* [rad/s^2] */
	float tau_mpc;   /* [N m] */
	float h_hat;     /* [rad/s^2] */
	float tau_cmd;   /* [N m] */
	float i_cmd;     /* [A] */
	float v_cmd;     /* [V] */
	float i_obs;     /* [A], NaN when the observer is off */
} hil_diag_t;

/* A fixed-point value in float: v / 2^q. */
float hil_q_float(int32_t v, uint8_t q);
/* hil_output_t in SI units (host bindings; the firmware converts what it sends itself). */
void hil_output_diag(const hil_output_t *o, hil_diag_t *d);
/* sizeof(hil_fxk_t) (hil_bench.codegen). */
uint16_t hil_fxk_size(void);

/* The model's constants in the step's formats, from the parameters at init (hil_fxk_init;
 * each field's format is given there). Mass-like constants are divided by S = Ip + M l^2
 * (kg m^2) so that they are of order one for any vehicle's size. int32 only, no padding:
 * the firmware's build gets them from the host library as a flat list (hil_bench.codegen). */
typedef struct {
	int32_t gyro, acc, enc, d_max, inv_T, dr_max, r, inv_r, h, h_q20;
	int32_t comp_b, comp_aT, T, half_T, speed_alpha, tdc_alpha, tdc_gain, innov_alpha;
	int32_t obs_gain, h_max, tilt, gate, tilt_gain;
	int32_t m11, m22_r, ml, ml_r, mgl, b_m, b_m_r, b_w_r2, m11m22, ml_m11, inv_S, S;
	int32_t psi[3][3], gam[HIL_MAX_DELAY][3], df[3];
	int32_t k_pitch, k_rate, k_speed;
	int32_t inv_2K, K2, K, Ke, R, L_T, T_L, duty_per_v, v_per_duty, i_max, tau_sat, u_max, e_rl,
		g_rl;
} hil_fxk_t;

/* Controller state: allocate statically (firmware) or with hil_core_abi() sizes (Python).
 * Fixed point, formats as hil_output_t's. */
typedef struct {
	const hil_params_t *p;
	hil_fxk_t k;
	/* The vehicle's estimates, kept by hil_ctrl_reset. */
	uint8_t have_pitch; /* the pitch estimate is initialised */
	int32_t pitch;      /* pitch estimate, HIL_Q_ANGLE */
	int32_t speed;      /* filtered axle speed, HIL_Q_RATE */
	int32_t sn, cs;     /* sine and cosine of the last pitch estimate, Q24 */
	/* The controller's history, from here to the end: zero after hil_ctrl_reset. */
	uint8_t started; /* samples seen since init or reset, saturating at 2 */
	uint8_t hist_head;
	uint8_t acc_sat;       /* the last sample's accelerometer was at full scale */
	int32_t prev_rate;     /* last gyro rate, HIL_Q_RATE */
	uint32_t prev_enc_sum; /* last sum of both encoder counts (wrapping) */
	int32_t prev_fx;       /* model at the previous sample (TDC, estimator): HIL_Q_ACCEL */
	int32_t prev_bx;       /* x'' per N m, Q20 */
	int32_t prev_f;        /* HIL_Q_ACCEL */
	int32_t prev_b;        /* theta'' per N m, Q20 */
	int32_t h_hat;         /* HIL_Q_ACCEL */
	int32_t i_prev;        /* last current demand per wheel, HIL_Q_CURRENT */
	/* Kinematic estimator: the last sample's specific force (Q20), the axle speed
	 * (unfiltered, HIL_Q_RATE) at this sample and the last, the innovation's low-pass (Q20)
	 * and the samples it has been outside the gate. */
	int32_t prev_ax, prev_az, axle, axle_prev, innov;
	uint16_t rejected;
	/* Motor-current observer: the current per wheel at the sample, the relative motor
	 * speed over the last period (HIL_Q_RATE), and the voltages issued (newest at
	 * hist_head, HIL_Q_VOLTAGE). */
	int32_t i_obs;
	int32_t w_meas;
	int32_t v_hist[HIL_HIST_LEN];
	int32_t tau_hist[HIL_HIST_LEN];  /* commanded torques, newest at hist_head, HIL_Q_TORQUE */
	int16_t plan[HIL_QP_MAX_BLOCKS]; /* the horizon MPC's last solution (Q12), warm start */
} hil_ctrl_t;

void hil_ctrl_init(hil_ctrl_t *c, const hil_params_t *p);
/* hil_ctrl_init in two halves: the constants in fixed point from the parameters (float
 * arithmetic; the firmware has them from its build, hil_bench.codegen), and the start with
 * c->k already filled. */
void hil_fxk_init(hil_fxk_t *k, const hil_params_t *p);
void hil_ctrl_start(hil_ctrl_t *c, const hil_params_t *p);
/* After a gap in the frames (failsafe): forget the controller's history (torques, TDC,
 * last samples), keep the pitch and speed estimates, which describe the vehicle. */
void hil_ctrl_reset(hil_ctrl_t *c);
void hil_ctrl_step(hil_ctrl_t *c, const hil_sensor_t *s, hil_output_t *out);
/* hil_ctrl_step, its result in SI units: one call a step for a host binding. */
void hil_ctrl_step_diag(hil_ctrl_t *c, const hil_sensor_t *s, hil_diag_t *d);
/* hil_ctrl_step_diag for n controllers at once (arrays of n each, every controller
 * initialised with its own parameters): one call a step for a batch of SIL runs (host
 * only: the firmware has one controller). */
void hil_ctrl_step_batch(hil_ctrl_t *c, const hil_sensor_t *s, hil_diag_t *d, uint16_t n);

/* The controller's model: theta'' = f + b tau and x'' = fx + bx tau at state
 * s = {x, theta, x', theta'} (x does not enter). */
void hil_model_affine(const hil_params_t *p, const float s[4], float *fx, float *bx, float *f,
                      float *b);

/* The model linearised upright at rest in (theta, x', theta'): ds/dt = A s + B tau. */
void hil_model_linear(const hil_params_t *p, float a[3][3], float b[3]);

/* The horizon MPC's box at motor speed w (Q24 rad/s, relative to the body): the summed
 * torque the motors can give under the current and the duty limit, in Q12 of qp.u_scale,
 * rounded inwards (the plan never leaves the motors' limits). */
void hil_qp_box(const hil_qp_t *qp, int32_t w, int16_t *lo, int16_t *hi);

/* The last plan shifted by one sample in place: the horizon MPC's warm start. */
void hil_qp_warm_start(const hil_qp_t *qp, int16_t w[HIL_QP_MAX_BLOCKS]);

/* The horizon MPC's QP: `iterations` projected fast-gradient steps from the plan w (Q12,
 * in: the warm start, out: the solution) for the predicted state s (pitch Q28, axle speed
 * Q24, pitch rate Q24) and TDC's share c of the summed torque (Q16 N m), lo <= w <= hi
 * (Q12). Integer arithmetic only. */
void hil_qp_solve(const hil_qp_t *qp, const int32_t s[3], int32_t c, int16_t lo, int16_t hi,
                  uint8_t iterations, int16_t w[HIL_QP_MAX_BLOCKS]);

/* The plan's first block as a summed torque, Q16 N m (the upper layer's torque plus TDC's
 * share). */
int32_t hil_qp_torque(const hil_qp_t *qp, const int16_t w[HIL_QP_MAX_BLOCKS]);

/* FNV-1a (32 bit) over the bytes of *p. hil_params_t has no padding on the AVR or x86-64
 * and both are little-endian IEEE-754, so host, firmware and Python agree on it. */
uint32_t hil_params_hash(const hil_params_t *p);

/* Sizes of the public structs (ctrl: what a host caller must allocate). */
typedef struct {
	uint16_t params;
	uint16_t sensor;
	uint16_t output;
	uint16_t ctrl;
} hil_core_abi_t;
void hil_core_abi(hil_core_abi_t *abi);

/* Layout and constants for a binding's checks (hil_layout.c; the firmware does not call
 * them, so the linker drops them from the AVR image). */
typedef struct {
	const char *name;
	uint16_t offset;
	uint16_t size;
} hil_field_t;
#define HIL_STRUCT_PARAMS 0u
#define HIL_STRUCT_SENSOR 1u
#define HIL_STRUCT_OUTPUT 2u
#define HIL_STRUCT_QP     3u
#define HIL_STRUCT_DIAG   4u
/* The fields of one public struct in declaration order (NULL for an unknown struct). */
const hil_field_t *hil_core_fields(uint8_t which, uint8_t *count);

typedef struct {
	const char *name;
	int32_t value;
} hil_const_t;
/* The constants a binding shares with the core (modes, flags, limits, duty scale). */
const hil_const_t *hil_core_constants(uint8_t *count);

#ifdef __cplusplus
}
#endif
#endif /* HIL_CORE_H */
