# Apex state of the SLIP hopper, published by the simulator at every flight apex.
# Axes: x forward, y lateral, z up; the 2D sagittal model has y = vy = 0. SI units.

std_msgs/Header header            # stamp = when this message was published (node clock)
uint64 step                       # step index, starts at 0, echoed by TouchdownCommand
string run_id                     # identifies the run (and its bag)

float64 x                         # m, in-line position at apex
float64 y                         # m, lateral position at apex
float64 z                         # m, apex height
float64 vx                        # m/s, forward speed at apex
float64 vy                        # m/s, lateral speed at apex

builtin_interfaces/Time deadline  # the command for this step must arrive before this time
float64 time_to_touchdown         # s, nominal fall time from apex to touchdown
builtin_interfaces/Time apex_time # when the hopper was at this apex in simulated real time (node clock);
                                  # later than the stamp never, earlier when the simulator's timer fired late
