uint8 KIND_DETECTED=0
uint8 KIND_TRACKED=1
std_msgs/Header header
float64[2] p1        # first point (u, v), pixels
float64[2] p2        # second point (u, v), pixels
uint8 kind
bool valid           # false: no line in this frame
float64 residual_px  # RMS distance of the fitted points to the line
