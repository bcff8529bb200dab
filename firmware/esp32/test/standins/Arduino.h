// STAND-IN for the compile check only (firmware/esp32/test/CMakeLists.txt): declarations of
// the arduino-esp32 2.0.x calls that src/main.cpp uses, with their real signatures where
// it matters. Nothing here is linked or run; the real headers come from PlatformIO.
#pragma once
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include <functional>

#include "esp_system.h"
#include "esp_timer.h"
#include "freertos/FreeRTOS.h"

#define SERIAL_8N1 0x800001c
#define LOW 0x0
#define HIGH 0x1
#define OUTPUT 0x03

class String {
 public:
  String(const char* s = "") : s_(s) {}
  const char* c_str() const { return s_; }
  unsigned int length() const { return static_cast<unsigned int>(strlen(s_)); }

 private:
  const char* s_;
};

typedef enum {
  UART_NO_ERROR,
  UART_BREAK_ERROR,
  UART_BUFFER_FULL_ERROR,
  UART_FIFO_OVF_ERROR,
  UART_FRAME_ERROR,
  UART_PARITY_ERROR
} hardwareSerial_error_t;
typedef std::function<void(hardwareSerial_error_t)> OnReceiveErrorCb;

class Stream {
 public:
  virtual ~Stream() = default;
  virtual int available() = 0;
  virtual int read() = 0;
  size_t write(const char* s);
  size_t printf(const char* fmt, ...) __attribute__((format(printf, 2, 3)));
};

class HardwareSerial : public Stream {
 public:
  explicit HardwareSerial(int uart_nr);
  void begin(unsigned long baud, uint32_t config = SERIAL_8N1, int8_t rxPin = -1,
             int8_t txPin = -1, bool invert = false, unsigned long timeout_ms = 20000UL,
             uint8_t rxfifo_full_thrhd = 112);
  void end(bool fullyTerminate = true);
  size_t setRxBufferSize(size_t new_size);
  void onReceiveError(OnReceiveErrorCb function);
  int available() override;
  int read() override;
  size_t read(uint8_t* buffer, size_t size);
};
extern HardwareSerial Serial;

class EspClass {
 public:
  uint32_t getFreeHeap();
  uint32_t getMinFreeHeap();
  void restart();
};
extern EspClass ESP;

void ledcSetup(uint8_t channel, uint32_t freq, uint8_t resolution_bits);
void ledcAttachPin(uint8_t pin, uint8_t channel);
void ledcWrite(uint8_t channel, uint32_t duty);
unsigned long millis();
void delay(uint32_t ms);
