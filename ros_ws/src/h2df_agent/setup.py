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
            "agent_node = h2df_agent.agent_node:main",
            "selector_node = h2df_agent.selector_node:main",
            "mpc_node = h2df_agent.mpc_node:main",
        ],
    },
)
