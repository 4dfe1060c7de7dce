uint8 SEVERITY_INFO=0
uint8 SEVERITY_WARNING=1
uint8 SEVERITY_FATAL=2   # ends the run with the status named by kind
std_msgs/Header header
string source            # the reporting node
string kind              # e.g. contact, features_lost, protective_stop, node_lost
string detail            # a sentence for a person
uint8 severity
