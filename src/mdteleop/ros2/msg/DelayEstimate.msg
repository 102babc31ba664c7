# The operator station's round-trip delay estimate.

std_msgs/Header header
float64 round_trip        # estimated round-trip delay [s]
float64 link_gain         # force scale applied for link supervision (1: fresh)
bool link_stale           # no telemetry for the stale time
