# rosdep keys for slip-stack's Python dependencies that have no Debian package (installed with pip).
# Use: echo "yaml file://$PWD/ros2_ws/rosdep.yaml" | sudo tee /etc/ros/rosdep/sources.list.d/10-slip.list
#      rosdep update && rosdep install --from-paths src --ignore-src
# The versions are pinned in ros2_ws/requirements.txt.
python3-mcap-pip:
  debian:
    pip:
      packages: [mcap]
  ubuntu:
    pip:
      packages: [mcap]
python3-mcap-ros2-support-pip:
  debian:
    pip:
      packages: [mcap-ros2-support]
  ubuntu:
    pip:
      packages: [mcap-ros2-support]
python3-hdrhistogram-pip:
  debian:
    pip:
      packages: [hdrhistogram]
  ubuntu:
    pip:
      packages: [hdrhistogram]
python3-rosbags-pip:
  debian:
    pip:
      packages: [rosbags]
  ubuntu:
    pip:
      packages: [rosbags]
python3-imageio-ffmpeg-pip:
  debian:
    pip:
      packages: [imageio-ffmpeg]
  ubuntu:
    pip:
      packages: [imageio-ffmpeg]
python3-dask-distributed-pip:
  debian:
    pip:
      packages: [dask, distributed]
  ubuntu:
    pip:
      packages: [dask, distributed]
python3-zarr-pip:
  debian:
    pip:
      packages: [zarr]
  ubuntu:
    pip:
      packages: [zarr]
python3-mujoco-core-pip:
  debian:
    pip:
      packages: [mujoco-core]
  ubuntu:
    pip:
      packages: [mujoco-core]
