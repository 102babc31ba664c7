# A model update: the stiffness of one map cell, as the TOP sent it.

std_msgs/Header header
uint32 seq
uint32 cell
float64 stiffness         # [N/m]
float64 rel_std           # relative standard deviation of the estimate
bool measured             # measured (true) or the prior (false)
float64 contact_time      # TOP time when the contact that produced it began [s]
