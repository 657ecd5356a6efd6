# Control for one step, answered by the controller to an ApexState.

std_msgs/Header header             # stamp = when the command was published (node clock)
uint64 step                        # echoes ApexState.step
float64 touchdown_angle            # rad, theta: leg angle from the downward vertical
float64 azimuth                    # rad, phi: leg azimuth, 0 = +x
float64 stiffness_compression      # N/m, k_c until the bottom (maximum compression)
float64 stiffness_decompression    # N/m, k_d after the bottom
string controller                  # name of the controller that produced it
float64 solve_time                 # s, wall-clock solve time
float64 predicted_cost             # one-step cost the controller predicted
bool fallback                      # true when this is the controller's declared fallback law

# latency breakdown, on the node clock (shared by every process of one machine)
builtin_interfaces/Time apex_received   # the ApexState reached the controller's callback
builtin_interfaces/Time solve_started   # the solve began (after any hand-off to a worker)
builtin_interfaces/Time solve_done      # the solve returned
