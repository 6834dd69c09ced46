# The actuation to apply in cycle k+1: the one command the selector (through
# the safety shield) lets reach the plant, the bridge or the MABX.

# Source of the command (field `source`).
uint8 SOURCE_AGENT=0            # a policy candidate (its name is in `agent`)
uint8 SOURCE_FALLBACK=1         # the safe steady-state map from the load request
uint8 SOURCE_HOLD=2             # the last applied actuation held (nothing else available)

# Bits of `shield_flags`: what the shield changed or found.
uint32 SHIELD_CLIPPED_BOUNDS=1          # at least one actuator clipped to its bound
uint32 SHIELD_RATE_LIMITED=2            # at least one per-cycle increment limited
uint32 SHIELD_PREDICTED_VIOLATION=4     # a candidate was rejected: predicted output beyond a hard limit (with margin)
uint32 SHIELD_NON_FINITE=8              # a candidate was rejected: NaN or infinity
uint32 SHIELD_LATE=16                   # a candidate was rejected: arrived after the deadline
uint32 SHIELD_STALE_INPUT=32            # the engine cycle was stale or invalid
uint32 SHIELD_FORCED=64                 # the source was forced by the operator (parameter)

std_msgs/Header header          # stamp: when the command was published
uint64 cycle                    # the cycle this command is for (k+1)
uint64 answers_cycle            # the engine cycle it answers (k)
uint8 source                    # one of SOURCE_*
string agent                    # name of the agent whose candidate was applied ("" unless SOURCE_AGENT)

float64 doi_main_ms             # main diesel injection duration, ms
float64 p2m_us                  # pilot-to-main injection separation, microseconds
float64 soi_main_deg            # start of main injection, crank-angle degrees before TDC
float64 doi_h2_ms               # hydrogen port-injection duration, ms

uint32 shield_flags             # SHIELD_* bits
