"""The ROS 2 package `vfd_msgs` (ros2/vfd_msgs): its .msg files, package.xml and
CMakeLists.txt, generated from `codec.MSG_DEFINITIONS`, the one source of the project's own
message layouts. `python -m vfd_hal.bridge.msgs ros2/` rewrites the package; the tests check
that the files in the repository are what this module generates.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vfd_hal import codec

PACKAGE = "vfd_msgs"
VERSION = "0.1.0"


def _dependencies() -> list[str]:
    deps = {"std_msgs"}
    for text in codec.MSG_DEFINITIONS.values():
        for line in text.splitlines():
            field_type = line.split("#")[0].split()[:1]
            if field_type and "/" in field_type[0]:
                deps.add(field_type[0].split("/")[0])
    return sorted(deps)


def package_files() -> dict[str, str]:
    """Path (relative to the package folder) → text."""
    names = sorted(n.rsplit("/", 1)[1] for n in codec.MSG_DEFINITIONS)
    files = {f"msg/{n}.msg": codec.MSG_DEFINITIONS[f"{PACKAGE}/msg/{n}"] for n in names}
    deps = _dependencies()
    depend = "".join(f"  <depend>{d}</depend>\n" for d in deps)
    files["package.xml"] = f"""<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>{PACKAGE}</name>
  <version>{VERSION}</version>
  <description>vfd-hal's own messages (GLR samples, discontinuity lines, detection events,
    laser state and command, lockstep ticks): the layouts of the vfd-hal bus, generated
    from vfd_hal/codec.py MSG_DEFINITIONS.</description>
  <maintainer email="vfd-hal@localhost">vfd-hal</maintainer>
  <license>MIT</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
{depend}  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
"""
    msgs = "".join(f'  "msg/{n}.msg"\n' for n in names)
    finds = "".join(f"find_package({d} REQUIRED)\n" for d in deps)
    files["CMakeLists.txt"] = f"""# Generated from vfd_hal/codec.py MSG_DEFINITIONS
# (python -m vfd_hal.bridge.msgs ros2/).
cmake_minimum_required(VERSION 3.8)
project({PACKAGE})

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
{finds}
rosidl_generate_interfaces(${{PROJECT_NAME}}
{msgs}  DEPENDENCIES {" ".join(deps)}
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
"""
    return files


def write_package(root: str | Path) -> list[Path]:
    """Write the package into `root`/vfd_msgs; returns the files written."""
    base = Path(root) / PACKAGE
    out = []
    for rel, text in package_files().items():
        p = base / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        out.append(p)
    return out


if __name__ == "__main__":
    for p in write_package(sys.argv[1] if len(sys.argv) > 1 else "ros2"):
        print(p)
