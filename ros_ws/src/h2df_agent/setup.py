from setuptools import find_packages, setup

PACKAGE = "h2df_agent"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={PACKAGE: ["data/policies/*/*", "data/fallback_map/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "agent_node = h2df_agent.executables:agent_node",
            "selector_node = h2df_agent.executables:selector_node",
            "mpc_node = h2df_agent.executables:mpc_node",
        ],
    },
)
