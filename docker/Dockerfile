# uav-ipp on a full ROS 2 Jazzy install: one image, one agent (or the sim) per container.
# Build from the repository root:  docker build -f docker/Dockerfile -t uav-ipp .
# ROS itself comes from the base image (apt), so only requirements/python.txt is installed here;
# requirements/ros-jazzy-wheels.txt is the PyPI substitute for machines without ROS.
FROM ros:jazzy-ros-base

SHELL ["/bin/bash", "-c"]
RUN apt-get update && apt-get install -y --no-install-recommends \
        python3-venv python3-pip python3-colcon-common-extensions \
        ros-jazzy-rosbag2-storage-mcap \
    && rm -rf /var/lib/apt/lists/*

# A venv that still sees the apt-installed rclpy and messages, holding the same pinned Python stack.
COPY requirements/python.txt /opt/uav_ipp/requirements/python.txt
RUN python3 -m venv --system-site-packages /opt/uav_ipp/venv \
    && /opt/uav_ipp/venv/bin/pip install --no-cache-dir \
        --extra-index-url https://download.pytorch.org/whl/cpu \
        -r /opt/uav_ipp/requirements/python.txt

COPY ros2_ws/src /opt/uav_ipp/ros2_ws/src
WORKDIR /opt/uav_ipp/ros2_ws
RUN source /opt/ros/jazzy/setup.bash \
    && source /opt/uav_ipp/venv/bin/activate \
    && colcon build --base-paths src --cmake-args -DBUILD_TESTING=OFF

ENV ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
COPY docker/entrypoint.sh /entrypoint.sh
ENTRYPOINT ["/entrypoint.sh"]
CMD ["bash"]
