# Mirrors scripts/setup.sh; see docker/README.md (not buildable on the dev machine).
FROM python:3.11-slim-bookworm

# iproute2 + util-linux: `ip link set lo up` / `unshare -n` used by scripts/test.sh
# git: clones / versioned installs
RUN apt-get update \
 && apt-get install -y --no-install-recommends iproute2 util-linux git ca-certificates \
 && rm -rf /var/lib/apt/lists/*

ENV ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
    ROS_DOMAIN_ID=42 \
    RMW_IMPLEMENTATION=rmw_fastrtps_cpp \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /arc-servo
COPY . /arc-servo
# Drop host build artefacts if the build context contained any.
RUN rm -rf .venv ros2_ws/build ros2_ws/install ros2_ws/log \
 && PYTHON=/usr/local/bin/python3.11 bash scripts/setup.sh

# unshare -n needs CAP_SYS_ADMIN (docker run --cap-add SYS_ADMIN, or --privileged);
# without it scripts/test.sh falls back to a plain run (discovery stays LOCALHOST).
CMD ["bash", "scripts/test.sh"]
