# Result of one simulated step, published by the simulator after every step.

uint8 NONE=0
uint8 FELL_BACKWARD=1        # horizontal speed negative at lift-off
uint8 BODY_BELOW_GROUND=2    # body went below the ground during stance
uint8 TAKEOFF_DOWNWARD=3     # vertical speed negative at lift-off
uint8 APEX_TOO_LOW=4         # next apex lower than the minimum apex height
uint8 NO_TOUCHDOWN=5         # apex too low for the leg angle
uint8 LEG_COLLAPSED=6        # body reached the foot
uint8 NON_FINITE=7           # non-finite state or control
uint8 STANCE_TIMEOUT=8       # no lift-off within the stance time limit
uint8 FOOT_SLIPPED=9         # the foot slid along the ground in stance (an engine plant: friction mu)

std_msgs/Header header
uint64 step
string run_id
bool success
uint8 failure
string failure_detail

# the command that was applied (the received one, or the fallback)
float64 touchdown_angle
float64 azimuth
float64 stiffness_compression
float64 stiffness_decompression
string controller
bool fallback_applied

bool deadline_missed          # no valid command for this step arrived before the deadline
bool rejected                 # a command arrived but was invalid (NaN, out of bounds, stale)
float64 command_latency       # s, apex publish -> command receipt (NaN when none arrived)

# the apex this step ended in (NaN when it failed)
float64 next_x
float64 next_y
float64 next_z
float64 next_vx
float64 next_vy
# when the simulator publishes that apex (node clock; zero when none follows): it knows it exactly, so a
# controller can be idle and warm when it comes instead of guessing from the last apex period
builtin_interfaces/Time next_apex_time

# latency breakdown of this step's command, on the node clock (zero time when no valid command arrived):
# apex_time -> apex_published (simulator timer) -> apex_received (DDS in) -> solve_started (queue)
# -> solve_done (solve) -> command_published -> command_received (DDS out) -> applied (the step)
builtin_interfaces/Time apex_time
builtin_interfaces/Time apex_published
builtin_interfaces/Time apex_received
builtin_interfaces/Time solve_started
builtin_interfaces/Time solve_done
builtin_interfaces/Time command_published
builtin_interfaces/Time command_received
builtin_interfaces/Time applied
