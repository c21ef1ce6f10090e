cmake_minimum_required(VERSION 3.21)
project(hcrl_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(action_msgs REQUIRED)

# Work-around for ROS 2 installed from PyPI wheels (a no-op on a normal ROS install): the wheels' CMake
# exports name include directories of the machine they were built on (e.g. /opt/python/cp311-cp311/...),
# which do not exist here, and CMake refuses imported targets with nonexistent INTERFACE_INCLUDE_DIRECTORIES.
# Drop just the entries that do not exist, from the targets imported so far (std_msgs and what it pulls in).
get_directory_property(_hcrl_imported_targets IMPORTED_TARGETS)
foreach(_target IN LISTS _hcrl_imported_targets)
  get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
  if(NOT _dirs)
    continue()
  endif()
  set(_kept "")
  foreach(_dir IN LISTS _dirs)
    # Keep generator expressions and existing directories; drop only plain paths that are missing.
    if(_dir MATCHES "\\$<" OR EXISTS "${_dir}")
      list(APPEND _kept "${_dir}")
    else()
      message(STATUS "hcrl_msgs: dropping missing include dir '${_dir}' of imported target ${_target}")
    endif()
  endforeach()
  if(NOT "${_kept}" STREQUAL "${_dirs}")
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
  endif()
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Observation.msg"
  "msg/InstructionList.msg"
  "msg/SubtaskArguments.msg"
  "msg/Termination.msg"
  "msg/Action.msg"
  "msg/EpisodeSummary.msg"
  "msg/ObservationBatch.msg"
  "msg/TerminationBatch.msg"
  "msg/SubtaskArgumentsBatch.msg"
  "msg/ActionBatch.msg"
  "action/ExecuteInstructions.action"
  DEPENDENCIES std_msgs sensor_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
