std_msgs/Header header
float64 glr          # GLR statistic
float64 jump_time    # estimated jump time (s, NaN if none)
float64[] jump       # estimated jump, one entry per force component (N)
bool alarm           # glr > threshold
float64 threshold
