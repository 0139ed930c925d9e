"""ament_python / setuptools build of objcd_ros (works with colcon and with pip -e)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "objcd_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/config/train", glob("config/train/*.yaml")),
    ],
    # the shipped default model travels with the Python package (load_default finds it beside the code)
    package_data={PACKAGE: ["py.typed", "models/*.safetensors", "models/*.yaml", "models/*.json"]},
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="objcd_ros developers",
    maintainer_email="dev@objcd-ros.invalid",
    description="OBJ-CDNet / EGMNet object-level scene change detection for ROS 2",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "objcd = objcd_ros.cli:main",
            "change_node = objcd_ros.ros.change_node:main",
        ],
    },
)
