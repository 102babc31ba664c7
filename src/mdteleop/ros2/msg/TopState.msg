# State of the mdteleop teleoperator (TOP) station, for the robot's controller and the lab's tools.
# Published on every change and at 10 Hz (reliable, transient local: a late subscriber gets the last one).

uint8 RUNNING=0
uint8 HOLD=1
uint8 STOPPED=2

std_msgs/Header header
uint8 status      # RUNNING: commands follow the operator; HOLD: hold position; STOPPED: safe stop (braking), re-arm needed
bool armed
uint32 session    # operator session number (increases with every new OP session)
string reason     # why the TOP holds or stopped ("" while running)
