# x2node-host: the firmware core on POSIX (serial port, pty or capture file -> gateway).
add_executable(x2node-host x2node_host.cpp ws_client.cpp)
target_compile_options(x2node-host PRIVATE ${WARN} -Wno-conversion -O2 -fno-exceptions -fno-rtti)
target_link_libraries(x2node-host PRIVATE x2node_opt)
# The core scripted from stdin, for the byte-for-byte comparison with the Python reference.
add_executable(x2node-trace x2node_trace.cpp)
target_compile_options(x2node-trace PRIVATE ${WARN} -Wno-conversion -O1 -fno-exceptions -fno-rtti ${SAN} -fno-sanitize=vptr)
target_link_libraries(x2node-trace PRIVATE x2node_san)
