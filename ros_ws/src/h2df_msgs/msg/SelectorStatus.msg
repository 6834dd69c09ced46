# What the selector decided for cycle k+1 and why; published with every Actuation.

std_msgs/Header header          # stamp: when the decision was published
uint64 cycle                    # the cycle the decision is for (k+1)
uint64 answers_cycle            # the engine cycle it answers (k)
uint8 source                    # Actuation.SOURCE_* of the applied command
string chosen                   # name of the chosen agent, "fallback" or "hold"
string leader                   # the agent the cascade tried first in this cycle
string reason                   # why this source was chosen, in words (e.g. "ppo late; td3 passed")
string operating_state          # the operating state that set the order (e.g. "transient", "steady", "near_limit")

string[] candidates             # agents considered, in cascade order
string[] rejections             # for each candidate: "" if accepted or not reached, else why it was rejected
bool[] offered                  # for each candidate: whether its candidate for this cycle arrived before the decision
float64[] predicted_costs       # for each candidate: the predicted cost that ranked it (NaN: none offered, not finite)

# What the decision acted on besides the engine cycle it answers, so that the bag alone reproduces it even when a
# candidate or a request never reached the recorder (a dying agent's last one)
float64 reference_imep_bar      # the load request for cycle k+1 it decided for, bar (NaN: none yet, a hold)
uint64 chosen_answers_cycle     # the engine cycle the chosen agent's candidate was computed from (0 unless an agent)
float64 chosen_doi_main_ms      # the chosen agent's candidate as it arrived, before the shield (NaN unless an agent)
float64 chosen_p2m_us
float64 chosen_soi_main_deg
float64 chosen_doi_h2_ms

# The GRU's one-step prediction of cycle k+1 under the applied command (NaN when unavailable)
float64 predicted_imep_bar
float64 predicted_nox_ppm
float64 predicted_soot_mg_m3
float64 predicted_mprr_bar_per_deg

uint32 shield_flags             # Actuation.SHIELD_* bits of the applied command
uint32 interventions            # shield interventions (clips, rate limits, rejections) in this cycle
# Latency on the selector's monotonic clock, microseconds
float64 turnaround_us           # the selector's own: the last input it waited for (the last awaited candidate or
                                # the request, engine cycle k if that came last, or the deadline firing) received
                                # to Actuation published
float64 loop_latency_us         # engine cycle k received to Actuation published: what the engine sees of the
                                # graph (the agents, the selector and their DDS hops)
