cmake_minimum_required(VERSION 3.0.2)
project(dvrk_radioguide)

find_package(catkin REQUIRED COMPONENTS message_generation std_msgs)

catkin_python_setup()

add_message_files(FILES ProbeReading.msg)
generate_messages(DEPENDENCIES std_msgs)

catkin_package(CATKIN_DEPENDS message_runtime std_msgs)

# Set by the Makefile's venv set-up; empty in an ordinary Noetic workspace.
set(DVRK_RADIOGUIDE_VENV "" CACHE PATH "Python venv to put on PATH in this workspace")
catkin_add_env_hooks(50.dvrk_radioguide_venv SHELLS sh DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR}/env-hooks)

file(GLOB DVRK_RADIOGUIDE_SCRIPTS ${CMAKE_CURRENT_SOURCE_DIR}/scripts/*.py)
catkin_install_python(PROGRAMS ${DVRK_RADIOGUIDE_SCRIPTS}
  DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})

install(DIRECTORY launch config urdf policies
  DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})

if(CATKIN_ENABLE_TESTING)
  find_package(rostest REQUIRED)
  file(GLOB DVRK_RADIOGUIDE_ROSTESTS RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/test/*.test)
  foreach(rostest_file ${DVRK_RADIOGUIDE_ROSTESTS})
    add_rostest(${rostest_file})
  endforeach()
endif()
