# What one camera frame shows (mdteleop's state frame: the OP draws the remote scene from it).
# header.stamp is the capture time.

std_msgs/Header header
uint32 frame                    # frame index
geometry_msgs/Point position    # tool point shown [m]
bool contact                    # the frame shows the tool touching the object
float64 depth                   # deformation shown [m]
float64 force                   # contact force at capture [N] (for overlays)
