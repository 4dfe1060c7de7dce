uint8 KIND_FUSED=0
uint8 KIND_FORCE_ONLY=1
std_msgs/Header header
uint8 kind
float64 t_s                      # time of the detection (s)
float64 glr
float64[] jump                   # estimated force jump (N)
geometry_msgs/Point position     # tool position, world/base frame (m)
float64 distance_px              # contact point to line (px, NaN if none)
