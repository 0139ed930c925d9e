"""ament_python / setuptools build of objcd_ros (works with colcon and with pip -e).

Every path is relative to this file, so the build does not depend on the working
directory. Installed files are listed in DATA_FILES / PACKAGE_DATA: add a folder
there (a glob relative to this file) and it is installed.
"""
import os
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "objcd_ros"
HERE = Path(__file__).resolve().parent
SRC = os.path.relpath(HERE)  # this folder as seen from the working directory ("." normally)


def files(pattern: str) -> list[str]:
    """Files matching ``pattern`` (a glob relative to this file), sorted, as paths setuptools finds."""
    return sorted(os.path.join(SRC, p.relative_to(HERE)) for p in HERE.glob(pattern) if p.is_file())


# (install folder under the prefix, files); empty globs install nothing.
DATA_FILES = [
    ("share/ament_index/resource_index/packages", files(f"resource/{PACKAGE}")),
    (f"share/{PACKAGE}", files("package.xml") + files("LICENSE")),
    (f"share/{PACKAGE}/launch", files("launch/*.launch.py")),
    (f"share/{PACKAGE}/config", files("config/*.yaml") + files("config/*.xml")),
    (f"share/{PACKAGE}/config/train", files("config/train/*.yaml")),
    (f"share/{PACKAGE}/models", files(f"{PACKAGE}/models/*.safetensors") + files(f"{PACKAGE}/models/*.yaml")),
]

# files inside the Python package (found with importlib.resources at run time)
PACKAGE_DATA = {PACKAGE: ["py.typed", "models/*.safetensors", "models/*.yaml", "models/*.json"]}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(where=str(HERE), include=[PACKAGE, f"{PACKAGE}.*"]),
    package_dir={"": SRC},
    data_files=[(dest, srcs) for dest, srcs in DATA_FILES if srcs],
    package_data=PACKAGE_DATA,
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="objcd_ros developers",
    maintainer_email="dev@objcd-ros.invalid",
    description="OBJ-CDNet / EGMNet object-level scene change detection for ROS 2",
    license="Apache-2.0",
    python_requires=">=3.10",
    # scripts into lib/objcd_ros, where `ros2 run objcd_ros ...` looks (as setup.cfg says; repeated
    # here because setup.cfg is read from the working directory only)
    options={"install": {"install_scripts": "$base/lib/" + PACKAGE},
             "develop": {"script_dir": "$base/lib/" + PACKAGE}},
    entry_points={
        "console_scripts": [
            "objcd = objcd_ros.cli:main",
            "change_node = objcd_ros.ros.change_node:main",
        ],
    },
)
