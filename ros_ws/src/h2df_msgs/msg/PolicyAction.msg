# One agent's candidate actuation for cycle k+1, offered to the selector.

std_msgs/Header header          # stamp: when the candidate was published
uint64 cycle                    # the cycle this candidate is for (k+1)
uint64 answers_cycle            # the engine cycle it was computed from (k)
string agent                    # the agent's name (e.g. "ppo", "td3", "mpc")

float64 doi_main_ms             # main diesel injection duration, ms
float64 p2m_us                  # pilot-to-main injection separation, microseconds
float64 soi_main_deg            # start of main injection, crank-angle degrees before TDC
float64 doi_h2_ms               # hydrogen port-injection duration, ms

float64 compute_time_us         # time to build the observation and evaluate the policy, microseconds
builtin_interfaces/Time received_stamp  # when the agent received the engine cycle it answers (for turnaround)
