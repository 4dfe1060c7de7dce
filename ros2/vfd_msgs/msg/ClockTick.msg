std_msgs/Header header  # stamp: tick time (s, < 0: stop); frame_id: the node
string[] keys           # keys the sender has published on
uint32[] counts         # messages put on each of them so far
