#ifndef config_h
#define config_h

/* A masfdi test plant on the Reference FMUs framework (tests/reference_fmus/): up to N_X states,
   one actuator input that saturates at +-u_max, one disturbance input, N_Y outputs with an
   additive sensor-fault input each:
       x' = A x + B sat(u) + Bd d,   y = C x + fs + Dd d,   sat(u) = max(-u_max, min(u_max, u)).
   An agent with fewer states fills the unused ones with decoupled, unexcited, unobserved modes. */

#define MODEL_IDENTIFIER SatPlant
#define INSTANTIATION_TOKEN "{6f0b8a3e-4b7a-4c55-9a51-5a7b1c0d2e11}"

#define CO_SIMULATION
#define MODEL_EXCHANGE

#define N_X 4
#define N_Y 2
#define MAX_CONTINUOUS_STATES N_X

#define GET_FLOAT64
#define SET_FLOAT64
#define GET_PARTIAL_DERIVATIVE

#define FIXED_SOLVER_STEP 1e-3
#define DEFAULT_STOP_TIME 10

typedef enum {
    vr_time,
    vr_x,                       /* x[1..N_X] */
    vr_der_x = vr_x + N_X,      /* der(x[1..N_X]) */
    vr_u = vr_der_x + N_X,
    vr_d,
    vr_fs,                      /* fs[1..N_Y] */
    vr_y = vr_fs + N_Y,         /* y[1..N_Y] */
    vr_A = vr_y + N_Y,          /* A[i,j], row-major */
    vr_B = vr_A + N_X * N_X,
    vr_Bd = vr_B + N_X,
    vr_C = vr_Bd + N_X,         /* C[i,j], row-major */
    vr_Dd = vr_C + N_Y * N_X,
    vr_u_max = vr_Dd + N_Y,
    vr_count
} ValueReference;

typedef struct {
    double x[N_X];
    double der_x[N_X];
    double u, d;
    double fs[N_Y];
    double y[N_Y];
    double A[N_X][N_X];
    double B[N_X];
    double Bd[N_X];
    double C[N_Y][N_X];
    double Dd[N_Y];
    double u_max;
} ModelData;

#endif /* config_h */
