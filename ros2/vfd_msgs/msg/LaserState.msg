std_msgs/Header header
bool on
