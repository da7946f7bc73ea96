/*
 * hil_ref.h - the float reference of the controller step (hil_ref.c): host tests only.
 */
#ifndef HIL_REF_H
#define HIL_REF_H

#include "hil_core.h"
#include "hil_model.h"

/* The float controller's state (hil_ctrl_t's, in SI units). */
typedef struct {
	const hil_params_t *p;
	hil_model_t k;
	/* The vehicle's estimates, kept by hil_ref_reset. */
	uint8_t have_pitch; /* the pitch estimate is initialised */
	float pitch;        /* complementary-filter pitch [rad] */
	float speed;        /* filtered axle speed [m/s] */
	float sn, cs;       /* sine and cosine of the last pitch estimate */
	/* The controller's history, from here to the end: zero after hil_ref_reset. */
	uint8_t started; /* samples seen since init or reset, saturating at 2 */
	uint8_t hist_head;
	float prev_rate;       /* last gyro rate [rad/s] */
	uint32_t prev_enc_sum; /* last sum of both encoder counts (wrapping) */
	float prev_fx;         /* model coefficients at the previous sample (TDC, estimator) */
	float prev_bx;
	float prev_f;
	float prev_b;
	float h_hat;
	float i_prev; /* last current demand per wheel [A] */
	/* Kinematic estimator: the last sample's specific force, the axle speed (unfiltered) at
	 * this sample and the last, the innovation's low-pass and the samples it has been
	 * outside the gate. */
	float prev_ax, prev_az, axle, axle_prev, innov;
	uint16_t rejected;
	uint8_t acc_sat; /* the last sample's accelerometer was at full scale */
	/* Motor-current observer: the current per wheel at the sample, the relative motor
	 * speed over the last period, and the voltages issued (newest at hist_head). */
	float i_obs;
	float w_meas;
	float v_hist[HIL_HIST_LEN];
	float tau_hist[HIL_HIST_LEN];    /* commanded torques, newest at hist_head */
	int16_t plan[HIL_QP_MAX_BLOCKS]; /* the horizon MPC's last solution (Q12), warm start */
} hil_ref_t;

void hil_ref_init(hil_ref_t *c, const hil_params_t *p);
void hil_ref_reset(hil_ref_t *c);
void hil_ref_step(hil_ref_t *c, const hil_sensor_t *s, hil_diag_t *out);
/* sizeof(hil_ref_t), for a binding's allocation. */
uint16_t hil_ref_size(void);

#endif /* HIL_REF_H */
