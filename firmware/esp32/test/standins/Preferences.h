// STAND-IN (compile check only): arduino-esp32 Preferences (NVS).
#pragma once
#include <stddef.h>
#include <stdint.h>

#include "Arduino.h"

class Preferences {
 public:
  bool begin(const char* name, bool readOnly = false, const char* partition_label = nullptr);
  void end();
  size_t putString(const char* key, const char* value);
  size_t getString(const char* key, char* value, size_t maxLen);
  size_t putUInt(const char* key, uint32_t value);
  uint32_t getUInt(const char* key, uint32_t defaultValue = 0);
};
