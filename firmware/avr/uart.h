/* uart.h - USART0 with RX and TX interrupts and ring buffers (ATmega328P). */
#ifndef HIL_UART_H
#define HIL_UART_H

#include <stdint.h>

void uart_init(void);
/* Next received byte into *b; 0 when the ring is empty. */
uint8_t uart_getc(uint8_t *b);
uint8_t uart_rx_pending(void);
/* Queue n bytes for sending; waits (sleeping) while the TX ring is full. */
void uart_write(const uint8_t *data, uint8_t n);
/* Bytes lost because the RX ring was full (wraps). */
extern volatile uint16_t uart_rx_overruns;

#endif
