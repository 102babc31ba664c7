# Something that happened at a station (link established, hold, safe stop, re-arm, ...).

std_msgs/Header header
string station
string kind
string text
