from glob import glob

from setuptools import find_packages, setup

PACKAGE = "h2df_bringup"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/launch", glob("launch/*.launch.py")),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml") + glob("config/*.json")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "reference_node = h2df_bringup.executables:reference_node",
            "recorder_node = h2df_bringup.executables:recorder_node",
            "live_node = h2df_bringup.executables:live_node",
        ],
    },
)
