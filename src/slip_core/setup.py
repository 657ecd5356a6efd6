from setuptools import find_packages, setup

package_name = "slip_core"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="slip-stack maintainers",
    maintainer_email="maintainers@slip-stack.org",
    description="Pure-Python core of slip-stack and the slip command line.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["slip = slip_core.cli:main"]},
)
