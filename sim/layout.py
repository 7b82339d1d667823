"""Column layout of the arrays the kernel steps: one row per robot (scenario).

The kernel (`sim.kernel`) reads and writes plain float64/int64 arrays so that numba compiles it
and one call can step any number of robots. These constants name the columns; `sim.engine`
packs typed Python objects into them and unpacks the results.
"""

# --- per-robot state, float64 [N, N_STATE] -------------------------------------------------
S_X = 0  # position x [m]
S_Y = 1  # position y [m]
S_YAW = 2  # yaw beta [rad], in (-pi, pi]
S_WR = 3  # right wheel speed [rad/s] (held by the driver's inner loop)
S_WL = 4  # left wheel speed [rad/s]
S_INT_L = 5  # integral term of the linear PID (sum of ki*e*dt) [command units]
S_INT_A = 6  # integral term of the angular PID
S_EL_PREV = 7  # previous e_l [m]
S_EA_PREV = 8  # previous e_a [rad]
S_DF_L = 9  # filtered derivative of e_l [m/s]
S_DF_A = 10  # filtered derivative of e_a [rad/s]
S_HAS_PREV = 11  # 1 once a control period has run
S_RULE_PREV = 12  # rule in force at the previous period (-1 before the first)
S_UL_PREV = 13  # previous linear command [command units]
S_UA_PREV = 14  # previous angular command
S_TS_L = 15  # time-domain smoothing: offset of the linear output at the last switch
S_TS_A = 16  # ... of the angular output
S_TS_AGE = 17  # time since the last switch [s]
S_MX = 18  # measured pose x [m] (sample and hold at the motion-capture rate)
S_MY = 19
S_MYAW = 20
S_MTX = 21  # measured target x [m]
S_MTY = 22
S_HX = 23  # metrics accumulators, M_COUNT columns from here (sim.metrics.update):
S_HY = 24  # UAV forward axis (unit vector)
S_PTX = 25  # previous true reference point x [m]
S_PTY = 26
S_SUM_CROSS = 27
S_N = 28
S_MAX_ALONG = 29
S_MAX_CROSS = 30
S_SUM_SS_CROSS = 31
S_N_SS = 32
S_SUM_SS_DIST = 33
S_LAST_OUT_T = 34
S_MAX_JUMP_L = 35
S_MAX_JUMP_A = 36
S_SWITCHES = 37
S_SUM_DIST = 38
S_SIDE0 = 39  # side of the UAV's track the UGV was on when the UAV first moved (2: not yet)
S_MAX_OVER = 40
S_MAX_SW_JUMP_L = 41  # largest jump of u_linear in a period where the rule changed
S_MAX_SW_JUMP_A = 42
M_FIRST = S_HX
M_COUNT = 20
S_PATH = 43  # distance travelled [m]
S_PG_KP_L = 44  # gains in force at the previous period (time-domain smoothing needs the old
S_PG_KD_L = 45  # rule's kp and kd; kept here, not as an index into a table that may change)
S_PG_KP_A = 46
S_PG_KD_A = 47
S_EA_HELD = 48  # |e_a| the rule match reads while inside the arrival radius
S_INSIDE = 49  # 1 while inside the arrival radius (left beyond twice the radius)
S_LAT_HEAD = 50  # ring buffer of delayed commands: write index
S_LAT_BUF = 51  # then MAX_LATENCY_STEPS pairs (u_linear, u_angular)
MAX_LATENCY_STEPS = 32
N_STATE_PAPER = S_LAT_BUF + 2 * MAX_LATENCY_STEPS
"""The state columns of the paper's controllers (the kernel's stored reference cases hash these)."""
# The memory of the related work's controllers and switching methods, appended so that the
# columns above keep their places (each block is cleared with the rest by sim.engine.reset_state).
S_PP0 = N_STATE_PAPER  # pure pursuit: the UAV's recent track and its bookkeeping
N_PP_STATE = 72
S_SW0 = S_PP0 + N_PP_STATE  # switching without a bump: velocity form, bumpless, gain filter, rate
N_SW_STATE = 12
N_STATE = S_SW0 + N_SW_STATE
# Switching without a bump (block S_SW0): the gain filter's gains in force (GAIN_NAMES'
# order), and the kp, kd of the previous period that tell the bumpless switch a change.
S_SW_GF0 = S_SW0 + 0  # filter: the six filtered gains
S_SW_GF_ON = S_SW0 + 6  # filter: 1 once the filter holds gains
S_SW_BL_KP_L = S_SW0 + 7  # bumpless: kp_l, kd_l, kp_a, kd_a of the previous period
S_SW_BL_KD_L = S_SW0 + 8
S_SW_BL_KP_A = S_SW0 + 9
S_SW_BL_KD_A = S_SW0 + 10

# --- per-robot float parameters, float64 [N, N_PARAM] --------------------------------------
P_X0 = 0  # start pose
P_Y0 = 1
P_YAW0 = 2
P_R = 3  # wheel radius [m]
P_TRACK = 4  # distance between the drive wheels [m]
P_WHEEL_MAX = 5  # wheel speed limit [rad/s]
P_WHEEL_ACC = 6  # wheel acceleration limit [rad/s^2]
P_WHEEL_TAU = 7  # inner wheel-speed loop time constant [s]
P_SCALE = 8  # command scale: m/s (rad/s) per unit of u_linear (u_angular)
P_V_MAX = 9  # driver's linear speed limit [m/s]
P_W_MAX = 10  # driver's turn rate limit [rad/s]
P_GAIN0 = 11  # fixed gains of the traditional PID: kp_a, ki_a, kd_a, kp_l, ki_l, kd_l
P_HALF_L = 17  # error-domain smoothing: half band width on e_l [m]
P_HALF_A = 18  # ... on |e_a| [rad]
P_WINDOW = 19  # time-domain smoothing window [s]
P_DTAU = 20  # derivative filter time constant [s]
P_SIG_POS = 21  # pose measurement noise, std [m]
P_SIG_YAW = 22  # yaw measurement noise, std [rad]
P_SIG_FLOOR = 23  # floor unevenness: relative std of each wheel's ground speed
P_OFF_X = 24  # formation offset: reference = UAV ground position + offset [m]
P_OFF_Y = 25
P_TOL = 26  # metrics: settling tolerance [m]
P_SS_FROM = 27  # metrics: steady-state window starts at this time [s]
P_HEAD_VMIN = 28  # metrics: UAV speed above which its forward axis is updated [m/s]
P_ARRIVE = 29  # arrival radius [m]: inside it the heading command holds still (0: off);
# entered below the radius, left beyond twice it, so that noise at the edge does not chatter
P_TGT0 = 30  # target parameters (sim.target)
N_TGT = 16
# The related work's parameters, appended (see the state's blocks above).
P_PP0 = P_TGT0 + N_TGT  # pure pursuit: lookahead, gains
N_PP_PARAM = 6
P_SW0 = P_PP0 + N_PP_PARAM  # switching without a bump: filter time constant, rate limits
N_SW_PARAM = 4
P_FZ0 = P_SW0 + N_SW_PARAM  # fuzzy gain scheduler
N_FZ_PARAM = 4
N_PARAM = P_FZ0 + N_FZ_PARAM
P_SW_TAU = P_SW0 + 0  # filter: the gains' time constant [s]
P_SW_RATE_L = P_SW0 + 1  # rate: most change of u_linear [command units / s]
P_SW_RATE_A = P_SW0 + 2  # ... of u_angular

# --- per-robot integer parameters, int64 [N, N_IPARAM] -------------------------------------
I_CTRL = 0  # CTRL_* below
I_SMOOTH = 1  # SMOOTH_* below
I_KB = 2  # index of the rule table in the packed tables
I_SEED = 3  # noise seed
I_LATENCY = 4  # command latency [control periods]
I_MEAS_EVERY = 5  # pose measured every n control periods
I_TGT_KIND = 6
I_TBL_START = 7  # recorded trajectory: first row in the packed table
I_TBL_LEN = 8
I_SUBSTEPS = 9  # physics substeps per control period
I_FZ = 10  # fuzzy gain scheduler: index of its rule base in the packed fuzzy pool
N_IPARAM = 11

CTRL_PID = 0
CTRL_EXPERT = 1
CTRL_PURE_PURSUIT = 2
CTRL_SCHEDULED = 3  # the rule table's gains interpolated between the cells' centres
CTRL_FUZZY = 4
SMOOTH_NONE = 0
SMOOTH_ERROR = 1
SMOOTH_TIME = 2
SMOOTH_VELOCITY = 3  # the PID in velocity (incremental) form
SMOOTH_BUMPLESS = 4  # the integral re-initialised at a switch so the output is continuous
SMOOTH_GAIN_FILTER = 5  # a first-order filter on the gains
SMOOTH_RATE = 6  # a rate limit on the command

# --- per-step record, float64 [N, steps, N_REC] (only when a trace is asked for) -----------
REC_FIELDS = (
    "t", "x", "y", "yaw", "target_x", "target_y", "e_l", "e_a", "rule",
    "kp_a", "ki_a", "kd_a", "kp_l", "ki_l", "kd_l", "u_linear", "u_angular",
    "p_l", "i_l", "d_l", "p_a", "i_a", "d_a", "smooth_weight",
    "cubic_l_a", "cubic_l_b", "cubic_l_c", "cubic_l_d",
    "cubic_a_a", "cubic_a_b", "cubic_a_c", "cubic_a_d",
    "v", "omega", "wheel_r", "wheel_l", "cross_track", "along_track",
    "u_linear_raw", "u_angular_raw",
)  # fmt: skip
R_T = 0
R_X = 1
R_Y = 2
R_YAW = 3
R_TX = 4
R_TY = 5
R_EL = 6
R_EA = 7
R_RULE = 8
R_GAIN0 = 9
R_UL = 15
R_UA = 16
R_TERM0 = 17  # p_l, i_l, d_l, p_a, i_a, d_a
R_SHARE = 23
R_CUBIC0 = 24  # 8 values
R_V = 32
R_OMEGA = 33
R_WR = 34
R_WL = 35
R_CROSS = 36
R_ALONG = 37
R_UL_RAW = 38  # the commands as they would be without smoothing (hard rule's gains / no fade)
R_UA_RAW = 39
N_REC = len(REC_FIELDS)
