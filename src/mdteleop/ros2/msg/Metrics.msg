# Named scalar metrics and counters of a run (SI units, see the names); NaN where unknown.

std_msgs/Header header
string[] names
float64[] values
