# A model update: the plane n.x = d fitted from the distance sensors.

std_msgs/Header header
uint32 seq
geometry_msgs/Vector3 normal    # unit normal, out of the object
float64 offset                  # d [m]
float64 rms                     # fit residual [m]
