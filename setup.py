"""ament_python package: colcon builds it, and pip installs it into a plain venv."""

from glob import glob

from setuptools import find_packages, setup

package_name = "hydraulic_ftc"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "benchmarks"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "numpy",
        "scipy",
        "numba",
        "pyyaml",
        "matplotlib",
        "rich",
        "rosbags",
        "mcap",
        "mcap-ros2-support",
    ],
    zip_safe=True,
    maintainer="hydraulic_ftc developers",
    maintainer_email="dev@hydraulic-ftc.invalid",
    description="Finite-time output-feedback control of a hydraulic manipulator for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "hydraulic-ftc = hydraulic_ftc.cli:entry",
            "plant_simulator = hydraulic_ftc.nodes.plant_simulator:main",
            "ftc_observer = hydraulic_ftc.nodes.ftc_observer:main",
            "ftc_controller = hydraulic_ftc.nodes.ftc_controller:main",
            "trajectory_generator = hydraulic_ftc.nodes.trajectory_generator:main",
            "bag_recorder = hydraulic_ftc.nodes.bag_recorder:main",
        ],
    },
)
