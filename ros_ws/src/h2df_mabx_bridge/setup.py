from setuptools import find_packages, setup

PACKAGE = "h2df_mabx_bridge"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "bridge_node = h2df_mabx_bridge.executables:bridge_node",
            "virtual_mabx = h2df_mabx_bridge.virtual_mabx:main",
        ],
    },
)
