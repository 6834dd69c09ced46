# One engine cycle k as measured: its outputs, the actuation applied in it, and
# its context. Published once per cycle by the plant (GRU surrogate), a bag
# replay, or the MABX bridge; also the record type of imported engine data.
# A field that the source cannot give is NaN (floats) or false (flags).

# Source of the cycle (field `source`).
uint8 SOURCE_UNKNOWN=0
uint8 SOURCE_GRU_PLANT=1        # learned GRU surrogate (h2df_plant plant_node mode:=gru)
uint8 SOURCE_REPLAY=2           # a recorded bag played back (plant_node mode:=replay)
uint8 SOURCE_MABX=3             # the engine controller over UDP (h2df_mabx_bridge)
uint8 SOURCE_IMPORT=4           # imported from a logged test-bench file (h2df data import)

# Bits of `status_flags`.
uint32 STATUS_RL_ACTIVE=1            # the rig applied the host's actuation in this cycle
uint32 STATUS_FALLBACK_APPLIED=2     # the rig applied its own base calibration (no valid host command in time)
uint32 STATUS_ACTUATOR_SATURATED=4   # at least one actuator was clipped to its bound
uint32 STATUS_STALE=8                # the source had no fresh measurement; outputs repeat the last ones
uint32 STATUS_EXCITATION_ACTIVE=16   # random excitation of the actuators (system identification) was active

# Bits of `safety_stop_flags` (the bench's range stops).
uint32 SAFETY_STOP_LEVEL1=1     # level-1 range stop: soft limit exceeded, the rig backs off
uint32 SAFETY_STOP_LEVEL2=2     # level-2 range stop: hard limit exceeded, the rig cuts hydrogen

std_msgs/Header header          # stamp: end of cycle k (when its outputs were measured); frame_id: rig or plant name
uint64 cycle                    # cycle counter k, +1 per engine cycle; a jump is a lost cycle
uint8 source                    # one of SOURCE_*

# Outputs measured in cycle k
float64 imep_bar                # indicated mean effective pressure (engine load), bar
float64 nox_ppm                 # NOx concentration in the exhaust, ppm
float64 soot_mg_m3              # soot concentration in the exhaust, mg/m^3
float64 mprr_bar_per_deg        # maximum pressure rise rate, bar per crank-angle degree

# Actuation applied in cycle k
float64 doi_main_ms             # main diesel injection duration, ms
float64 p2m_us                  # pilot-to-main injection separation, microseconds
float64 soi_main_deg            # start of main injection, crank-angle degrees before TDC
float64 doi_h2_ms               # hydrogen port-injection duration, ms

# Context of cycle k
float64 engine_speed_rpm        # engine speed, rpm
float64 h2_energy_share_pct     # hydrogen share of the fuel energy, percent (NaN when unknown)
float64 ca50_deg                # crank angle of 50 % mass fraction burned, degrees after TDC (NaN when unknown)
bool load_request_valid         # true when the bench sent a load request in this cycle
float64 load_request_imep_bar   # the bench's load request (IMEP), bar; NaN when load_request_valid is false
uint32 status_flags             # STATUS_* bits
uint32 safety_stop_flags        # SAFETY_STOP_* bits
