/*
 * hil_model.h - the controller's model in float (hil_model.c): constants derived from the
 * parameters once, at init. The fixed-point step converts them to its own formats; the
 * float reference step (ref/hil_ref.c, host tests only) uses them directly.
 */
#ifndef HIL_MODEL_H
#define HIL_MODEL_H

#include "hil_core.h"

#define HIL_PI 3.14159265f

/* The predicted state: the axle position does not enter the dynamics, so it is left out. */
enum { TH = 0, XD = 1, THD = 2, NS = 3 };

/* Constants derived from the parameters once, so a step divides as little as possible
 * (a float division costs ~450 cycles on the AVR, a multiplication ~130). */
typedef struct {
	float m11;        /* M + 2m + 2 Iw / r^2 */
	float m22;        /* Ip + M l^2 */
	float m11m22;     /* m11 m22 */
	float m22_r;      /* m22 / r */
	float ml;         /* M l */
	float mgl;        /* M g l */
	float inv_r;      /* 1 / r */
	float b_m;        /* body-wheel friction */
	float b_m_r;      /* b_m / r */
	float b_w_r2;     /* b_w / r^2 */
	float inv_T;      /* 1 / T */
	float gyro_scale; /* LSB -> rad/s */
	float acc_scale;  /* LSB -> m/s^2 */
	float enc_scale;  /* encoder-sum counts per period -> rad/s of one wheel */
	float inv_2K;     /* 1 / (2 K): both wheels' torque -> one wheel's current */
	float K2;         /* 2 K */
	float inv_v_bat;  /* 1 / v_bat */
	float ml_m11;     /* M l / m11: an extra pitch acceleration's share of the axle's */
	float comp_b;     /* complementary filter: 1 - a, a = comp_tau / (comp_tau + T) */
	float comp_aT;    /* a T, the gyro path's weight times the period */
	float L_T;        /* L / T */
	float T_L;        /* T / L */
	float v_scale;    /* Q15 duty -> volts */
	float e_rl;       /* exp(-R T / L): the current's decay over a period without EMF */
	float g_rl;       /* (1 - e_rl) / R: the voltage's share, pm motor */
	/* The predictor (docs/controller.md): the state (theta, x', theta') where the new
	 * command acts is s0 + psi ds/dt(s0) + sum_j gam[j-1] (tau_j - tau_0), from the model
	 * linearised upright and discretised at T over 1 + predict_delay periods; ds/dt(s0) is
	 * the nonlinear model's. df: d theta''/d(theta, x', theta') upright, which carries the
	 * model's theta'' from s0 to the predicted state. */
	float psi[3][3];
	float gam[HIL_MAX_DELAY][3];
	float df[3];
	float tilt_gain; /* kinematic start: true over apparent tilt of a vehicle at rest, which
	                  * already falls, g / (g - x''/theta - h theta''/theta) upright */
} hil_model_t;

void hil_model_init(hil_model_t *k, const hil_params_t *p);

/* theta'' = f + b tau and x'' = fx + bx tau at s = (theta, x', theta'), sn and cs the
 * sine and cosine of theta. */
void hil_model_at(const hil_model_t *k, const float s[NS], float sn, float cs, float *fx, float *bx,
                  float *f, float *b);

/* sin and cos together, and e^-x for x >= -8, from basic float operations only: the same
 * bits on the host and the AVR. */
void hil_sincos_f(float x, float *sn, float *cs);
float hil_exp_neg_f(float x);

#endif /* HIL_MODEL_H */
