/*
 * hil_layout.c - the core's struct layouts and constants as data, so that a binding (the
 * ctypes mirror in hil_bench/core.py) can compare every field and constant it declares
 * with the compiled ones: a size check alone misses two fields of one type swapped.
 */
#include <math.h>
#include <stddef.h>

#include "hil_core.h"

#define MEMBER_SIZE(type, name) ((uint16_t)sizeof(((type *)0)->name))
/* A braced initializer in a macro: clang-format 14 would spread it over four lines. */
/* clang-format off */
#define FIELD(type, name) {#name, (uint16_t)offsetof(type, name), MEMBER_SIZE(type, name)}
#define CONST(name) {#name, (int32_t)(name)}
/* clang-format on */
#define COUNT(a) ((uint8_t)(sizeof(a) / sizeof((a)[0])))

static const hil_field_t params_fields[] = {
	FIELD(hil_params_t, M),
	FIELD(hil_params_t, m),
	FIELD(hil_params_t, l),
	FIELD(hil_params_t, Ip),
	FIELD(hil_params_t, Iw),
	FIELD(hil_params_t, r),
	FIELD(hil_params_t, g),
	FIELD(hil_params_t, b_m),
	FIELD(hil_params_t, b_w),
	FIELD(hil_params_t, K),
	FIELD(hil_params_t, Ke),
	FIELD(hil_params_t, R),
	FIELD(hil_params_t, L),
	FIELD(hil_params_t, v_bat),
	FIELD(hil_params_t, i_max),
	FIELD(hil_params_t, T),
	FIELD(hil_params_t, gyro_lsb_per_dps),
	FIELD(hil_params_t, acc_lsb_per_g),
	FIELD(hil_params_t, acc_height),
	FIELD(hil_params_t, enc_cpr),
	FIELD(hil_params_t, comp_tau),
	FIELD(hil_params_t, speed_alpha),
	FIELD(hil_params_t, est_gate),
	FIELD(hil_params_t, innov_alpha),
	FIELD(hil_params_t, obs_gain),
	FIELD(hil_params_t, k_pitch),
	FIELD(hil_params_t, k_rate),
	FIELD(hil_params_t, k_speed),
	FIELD(hil_params_t, tdc_gain),
	FIELD(hil_params_t, tdc_alpha),
	FIELD(hil_params_t, h_max),
	FIELD(hil_params_t, tilt_cutoff),
	FIELD(hil_params_t, qp),
	FIELD(hil_params_t, est_recover),
	FIELD(hil_params_t, mode),
	FIELD(hil_params_t, motor_type),
	FIELD(hil_params_t, predict_delay),
	FIELD(hil_params_t, tdc_delay),
	FIELD(hil_params_t, est_kind),
	FIELD(hil_params_t, current_kind),
};

static const hil_field_t qp_fields[] = {
	FIELD(hil_qp_t, m),          FIELD(hil_qp_t, g),    FIELD(hil_qp_t, shift),
	FIELD(hil_qp_t, u_scale),    FIELD(hil_qp_t, beta), FIELD(hil_qp_t, blocks),
	FIELD(hil_qp_t, iterations), FIELD(hil_qp_t, next), FIELD(hil_qp_t, a),
	FIELD(hil_qp_t, k_hi),       FIELD(hil_qp_t, k_lo), FIELD(hil_qp_t, u_q),
	FIELD(hil_qp_t, u_shift),    FIELD(hil_qp_t, k_sh), FIELD(hil_qp_t, series),
	FIELD(hil_qp_t, pad),
};

static const hil_field_t sensor_fields[] = {
	FIELD(hil_sensor_t, gyro), FIELD(hil_sensor_t, acc_x), FIELD(hil_sensor_t, acc_z),
	FIELD(hil_sensor_t, pad),  FIELD(hil_sensor_t, enc_l), FIELD(hil_sensor_t, enc_r),
};

#define OUTPUT_FIELDS(type)                                                                 \
	FIELD(type, duty), FIELD(type, flags), FIELD(type, pad), FIELD(type, pitch),            \
		FIELD(type, pitch_rate), FIELD(type, speed), FIELD(type, pred_pitch),               \
		FIELD(type, pred_rate), FIELD(type, pred_speed), FIELD(type, accel_des),            \
		FIELD(type, tau_mpc), FIELD(type, h_hat), FIELD(type, tau_cmd), FIELD(type, i_cmd), \
		FIELD(type, v_cmd), FIELD(type, i_obs)
static const hil_field_t output_fields[] = {OUTPUT_FIELDS(hil_output_t)};
static const hil_field_t diag_fields[] = {OUTPUT_FIELDS(hil_diag_t)};

const hil_field_t *hil_core_fields(uint8_t which, uint8_t *count)
{
	switch (which) {
	case HIL_STRUCT_PARAMS: *count = COUNT(params_fields); return params_fields;
	case HIL_STRUCT_SENSOR: *count = COUNT(sensor_fields); return sensor_fields;
	case HIL_STRUCT_OUTPUT: *count = COUNT(output_fields); return output_fields;
	case HIL_STRUCT_QP: *count = COUNT(qp_fields); return qp_fields;
	case HIL_STRUCT_DIAG: *count = COUNT(diag_fields); return diag_fields;
	default: *count = 0; return NULL;
	}
}

static const hil_const_t constants[] = {
	CONST(HIL_MAX_DELAY),         CONST(HIL_MODE_NONE),       CONST(HIL_MODE_MPC),
	CONST(HIL_MODE_MPC_TDC),      CONST(HIL_MOTOR_SERIES),    CONST(HIL_MOTOR_PM),
	CONST(HIL_DUTY_FULL_SCALE),   CONST(HIL_FLAG_BALANCING),  CONST(HIL_FLAG_SATURATED),
	CONST(HIL_FLAG_TILT_CUTOFF),  CONST(HIL_FLAG_FAILSAFE),   CONST(HIL_STAGE_END),
	CONST(HIL_STAGE_TDC),         CONST(HIL_STAGE_ESTIMATOR), CONST(HIL_STAGE_PREDICTOR),
	CONST(HIL_STAGE_UPPER),       CONST(HIL_STAGE_MOTOR),     CONST(HIL_STAGE_OUTPUT),
	CONST(HIL_STAGE_QP),          CONST(HIL_MODE_HMPC),       CONST(HIL_MODE_HMPC_TDC),
	CONST(HIL_QP_MAX_BLOCKS),     CONST(HIL_QP_ONE),          CONST(HIL_STAGE_FGM),
	CONST(HIL_EST_COMPLEMENTARY), CONST(HIL_EST_KINEMATIC),   CONST(HIL_CURRENT_COMMANDED),
	CONST(HIL_CURRENT_OBSERVED),  CONST(HIL_Q_ANGLE),         CONST(HIL_Q_RATE),
	CONST(HIL_Q_ACCEL),           CONST(HIL_Q_TORQUE),        CONST(HIL_Q_CURRENT),
	CONST(HIL_Q_VOLTAGE),         CONST(HIL_I_OBS_OFF),       CONST(HIL_QP_Q_PITCH),
	CONST(HIL_QP_Q_SPEED),        CONST(HIL_QP_Q_TORQUE),     CONST(HIL_QP_Q_GRAD),
};

const hil_const_t *hil_core_constants(uint8_t *count)
{
	*count = COUNT(constants);
	return constants;
}

float hil_q_float(int32_t v, uint8_t q)
{
	return ldexpf((float)v, -(int)q);
}

void hil_output_diag(const hil_output_t *o, hil_diag_t *d)
{
	d->duty[0] = o->duty[0];
	d->duty[1] = o->duty[1];
	d->flags = o->flags;
	d->pad[0] = d->pad[1] = d->pad[2] = 0;
	d->pitch = hil_q_float(o->pitch, HIL_Q_ANGLE);
	d->pitch_rate = hil_q_float(o->pitch_rate, HIL_Q_RATE);
	d->speed = hil_q_float(o->speed, HIL_Q_RATE);
	d->pred_pitch = hil_q_float(o->pred_pitch, HIL_Q_ANGLE);
	d->pred_rate = hil_q_float(o->pred_rate, HIL_Q_RATE);
	d->pred_speed = hil_q_float(o->pred_speed, HIL_Q_RATE);
	d->accel_des = hil_q_float(o->accel_des, HIL_Q_ACCEL);
	d->tau_mpc = hil_q_float(o->tau_mpc, HIL_Q_TORQUE);
	d->h_hat = hil_q_float(o->h_hat, HIL_Q_ACCEL);
	d->tau_cmd = hil_q_float(o->tau_cmd, HIL_Q_TORQUE);
	d->i_cmd = hil_q_float(o->i_cmd, HIL_Q_CURRENT);
	d->v_cmd = hil_q_float(o->v_cmd, HIL_Q_VOLTAGE);
	d->i_obs = o->i_obs == HIL_I_OBS_OFF ? NAN : hil_q_float(o->i_obs, HIL_Q_CURRENT);
}

uint16_t hil_fxk_size(void)
{
	return (uint16_t)sizeof(hil_fxk_t);
}

void hil_ctrl_step_diag(hil_ctrl_t *c, const hil_sensor_t *s, hil_diag_t *d)
{
	hil_output_t o;
	hil_ctrl_step(c, s, &o);
	hil_output_diag(&o, d);
}

void hil_ctrl_step_batch(hil_ctrl_t *c, const hil_sensor_t *s, hil_diag_t *d, uint16_t n)
{
	for (uint16_t i = 0; i < n; i++)
		hil_ctrl_step_diag(&c[i], &s[i], &d[i]);
}
