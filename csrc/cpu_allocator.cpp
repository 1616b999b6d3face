// libtorch's CPU allocator with the large blocks taken from vismvsnet's cache
// (src/runtime/large_blocks.rs, which implements the two vismvs_large_block_* functions).
//
// Blocks below the installed size go to c10::alloc_cpu / c10::free_cpu, what libtorch's default
// CPU allocator calls. Every block gets the same deleter with the data pointer as its context, so
// the raw interface (raw_allocate / raw_deallocate) works as with the default allocator.

#include <c10/core/Allocator.h>
#include <c10/core/CPUAllocator.h>
#include <c10/core/impl/alloc_cpu.h>

#include <cstddef>

extern "C" void* vismvs_large_block_alloc(std::size_t bytes);
extern "C" int vismvs_large_block_free(void* ptr);

namespace {

void delete_block(void* ptr) {
  if (!vismvs_large_block_free(ptr)) {
    c10::free_cpu(ptr);
  }
}

struct LargeBlockAllocator final : c10::Allocator {
  std::size_t min_bytes = 0;

  c10::DataPtr allocate(std::size_t n) override {
    void* ptr = n >= min_bytes ? vismvs_large_block_alloc(n) : nullptr;
    if (ptr == nullptr) {
      // Small, or the cache found no memory: libtorch's allocator (which reports running out).
      ptr = c10::alloc_cpu(n);
    }
    return {ptr, ptr, &delete_block, c10::Device(c10::DeviceType::CPU)};
  }

  c10::DeleterFnPtr raw_deleter() const override { return &delete_block; }

  void copy_data(void* dest, const void* src, std::size_t count) const override {
    default_copy_data(dest, src, count);
  }
};

}  // namespace

// Priority 1: above libtorch's default CPU allocator (registered with 0). The object is never
// destroyed: libtorch may still allocate while static objects are torn down at exit.
extern "C" void vismvs_install_cpu_allocator(std::size_t min_bytes) {
  auto* allocator = new LargeBlockAllocator();
  allocator->min_bytes = min_bytes;
  c10::SetCPUAllocator(allocator, 1);
}
