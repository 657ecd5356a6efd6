from glob import glob

from setuptools import find_packages, setup

package_name = "slip_bringup"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        ("share/" + package_name + "/config", glob("config/*.yaml") + glob("config/*.json")),
        # the committed models, so that `ros2 launch` finds them from any directory (ament_index share)
        ("share/" + package_name + "/models", glob("../../models/*.npz") + glob("../../models/manifest.json")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="slip-stack maintainers",
    maintainer_email="maintainers@slip-stack.org",
    description="Launch files, parameter YAML and the recorder/replay nodes of slip-stack.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "slip_recorder = slip_bringup.recorder:main",
            "slip_replay = slip_bringup.replay:main",
            "slip_ping = slip_bringup.ping:main",
            "slip_lifecycle = slip_bringup.lifecycle:main",
        ]
    },
)
