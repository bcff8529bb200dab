# Firmware tests: the portable core (lib/x2node) built for this machine with sanitizers and
# tested with doctest; a benchmark; x2node-host; a compile check of the ESP32 glue against
# stand-in headers; and, when Debian's RISC-V toolchain and QEMU are installed, the core and
# a self-contained test runner cross-built for rv32imc (the ESP32-C3) and run under QEMU.
# scripts/test runs: cmake -S firmware/esp32/test -B build/firmware -G Ninja && build && ctest
cmake_minimum_required(VERSION 3.16)
project(x2node_firmware_tests C CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Debug)
endif()

get_filename_component(REPO ${CMAKE_CURRENT_SOURCE_DIR}/../../.. ABSOLUTE)
get_filename_component(FW ${CMAKE_CURRENT_SOURCE_DIR}/.. ABSOLUTE)
set(CORE ${FW}/lib/x2node)
file(GLOB CORE_SRC CONFIGURE_DEPENDS ${CORE}/src/*.cpp)
set(X2_JSON ${REPO}/tests/vectors/x2_vectors.json)
set(NODE_JSON ${REPO}/tests/vectors/node_frames.json)

find_package(Python3 REQUIRED COMPONENTS Interpreter)
set(GEN ${CMAKE_CURRENT_BINARY_DIR}/generated)
add_custom_command(
  OUTPUT ${GEN}/golden_vectors.h
  COMMAND ${CMAKE_COMMAND} -E make_directory ${GEN}
  COMMAND Python3::Interpreter ${CMAKE_CURRENT_SOURCE_DIR}/gen_vectors.py ${X2_JSON} ${NODE_JSON}
          ${GEN}/golden_vectors.h
  DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/gen_vectors.py ${X2_JSON} ${NODE_JSON}
  COMMENT "golden vectors -> golden_vectors.h")
add_custom_target(golden_vectors DEPENDS ${GEN}/golden_vectors.h)

set(WARN -Wall -Wextra -Werror -Wshadow -Wconversion -Wno-sign-conversion)
set(SAN -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
# The core as on the target: no exceptions, no RTTI (vptr checks need RTTI).
set(CORE_FLAGS ${WARN} -fno-exceptions -fno-rtti)

add_library(x2node_san STATIC ${CORE_SRC})
target_include_directories(x2node_san PUBLIC ${CORE}/include)
target_compile_options(x2node_san PRIVATE ${CORE_FLAGS} ${SAN} -fno-sanitize=vptr)
target_link_options(x2node_san PUBLIC ${SAN})

add_library(x2node_opt STATIC ${CORE_SRC})
target_include_directories(x2node_opt PUBLIC ${CORE}/include)
target_compile_options(x2node_opt PRIVATE ${CORE_FLAGS} -O2)

find_path(DOCTEST_INCLUDE doctest/doctest.h REQUIRED)
add_executable(x2node_tests test_main.cpp test_framer.cpp test_messages.cpp test_uplink.cpp
                            test_link_motor.cpp)
add_dependencies(x2node_tests golden_vectors)
target_include_directories(x2node_tests PRIVATE ${GEN} ${DOCTEST_INCLUDE} ${CMAKE_CURRENT_SOURCE_DIR})
target_compile_options(x2node_tests PRIVATE ${WARN} -Wno-conversion ${SAN} -fno-sanitize=vptr)
target_link_libraries(x2node_tests PRIVATE x2node_san)
enable_testing()
add_test(NAME core_unit_tests COMMAND x2node_tests)

add_executable(x2node_bench bench_host.cpp)
target_compile_options(x2node_bench PRIVATE ${WARN} -Wno-conversion -O2 -fno-exceptions -fno-rtti)
target_link_libraries(x2node_bench PRIVATE x2node_opt)
add_test(NAME core_benchmark_figures COMMAND x2node_bench)

if(EXISTS ${FW}/host/CMakeLists.txt)
  add_subdirectory(${FW}/host ${CMAKE_CURRENT_BINARY_DIR}/host)
endif()
if(EXISTS ${FW}/src/main.cpp)
  # The ESP32 glue compiled against stand-ins of the Arduino/ESP-IDF calls it uses: the glue
  # and the core's interfaces stay in step without the real toolchain (nothing is linked).
  add_library(esp32_glue_compile_check OBJECT ${FW}/src/main.cpp)
  target_include_directories(esp32_glue_compile_check PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/standins
                                                              ${CORE}/include)
  target_compile_options(esp32_glue_compile_check PRIVATE ${WARN} -Wno-conversion -fno-exceptions -fno-rtti)
  add_test(NAME esp32_glue_compiles
           COMMAND ${CMAKE_COMMAND} --build ${CMAKE_BINARY_DIR} --target esp32_glue_compile_check)
endif()

# ---------------------------------------------------------------- rv32imc under QEMU
find_program(RV_GCC riscv64-unknown-elf-gcc)
find_program(RV_SIZE riscv64-unknown-elf-size)
find_program(QEMU_RV32 qemu-system-riscv32)
if(RV_GCC AND RV_SIZE AND QEMU_RV32)
  set(RV_FLAGS -x c++ -std=c++17 -march=rv32imc -mabi=ilp32 -Os -fno-exceptions -fno-rtti
      -nostdlib++ -ffunction-sections -fdata-sections -Wall -Wextra -Werror
      --specs=picolibc.specs --oslib=semihost --crt0=semihost)
  set(RV_LINK -Wl,--gc-sections -Wl,--defsym=__flash=0x80000000 -Wl,--defsym=__flash_size=0x400000
      -Wl,--defsym=__ram=0x80400000 -Wl,--defsym=__ram_size=0x200000
      -Wl,--defsym=__stack_size=0x1000)
  set(RV_ELF ${CMAKE_CURRENT_BINARY_DIR}/x2node_rv32.elf)
  add_custom_command(
    OUTPUT ${RV_ELF}
    COMMAND ${RV_GCC} ${RV_FLAGS} -I${CORE}/include -I${GEN} -I${CMAKE_CURRENT_SOURCE_DIR}
            ${CMAKE_CURRENT_SOURCE_DIR}/rv32_runner.cpp ${CORE_SRC} ${RV_LINK} -o ${RV_ELF}
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/rv32_runner.cpp ${CMAKE_CURRENT_SOURCE_DIR}/bench_scenario.h
            ${CMAKE_CURRENT_SOURCE_DIR}/golden_encode.h
            ${CORE_SRC} ${GEN}/golden_vectors.h
    COMMENT "rv32imc: core + test runner")
  # The core alone at -Os, for its code and static RAM size.
  set(RV_CORE_OBJS)
  foreach(src ${CORE_SRC})
    get_filename_component(name ${src} NAME_WE)
    set(obj ${CMAKE_CURRENT_BINARY_DIR}/rv32_core_${name}.o)
    add_custom_command(OUTPUT ${obj}
      COMMAND ${RV_GCC} ${RV_FLAGS} -I${CORE}/include -c ${src} -o ${obj}
      DEPENDS ${src} COMMENT "rv32imc: ${name}")
    list(APPEND RV_CORE_OBJS ${obj})
  endforeach()
  add_custom_target(rv32 ALL DEPENDS ${RV_ELF} ${RV_CORE_OBJS})
  add_test(NAME rv32imc_core_tests_under_qemu
           COMMAND ${QEMU_RV32} -machine virt -nographic -bios none -icount shift=0
                   -kernel ${RV_ELF} -semihosting-config enable=on,target=native)
  add_test(NAME rv32imc_core_size COMMAND ${RV_SIZE} -t ${RV_CORE_OBJS})
else()
  message(STATUS "riscv64-unknown-elf-gcc or qemu-system-riscv32 missing: no rv32imc tests")
endif()
