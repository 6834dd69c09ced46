# The load request (IMEP reference) for cycle k, from the reference node (a
# generated cycle, a CSV load cycle or a bag) or from the bench through the bridge.

# Origin of the request (field `origin`).
uint8 ORIGIN_GENERATED=0        # the built-in generator of steps and ramps
uint8 ORIGIN_CSV=1              # a user's load cycle (CSV column imep_ref_bar)
uint8 ORIGIN_BAG=2              # a recorded bag
uint8 ORIGIN_BENCH=3            # the test bench's request, via the MABX bridge

std_msgs/Header header          # stamp: when the reference was published
uint64 cycle                    # the cycle k this reference applies to
uint8 origin                    # one of ORIGIN_*
float64 imep_ref_bar            # requested IMEP, bar
